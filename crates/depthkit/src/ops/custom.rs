//! What the custom ops share: the slice a layout describes, and kernel errors as candle's.

/// The contiguous slice a layout describes, or an error naming the op and the operand for a
/// strided view (custom ops are handed whole storages).
pub(crate) fn contiguous<'a, T>(
    data: &'a [T],
    layout: &candle::Layout,
    op: &str,
    what: &str,
) -> candle::Result<&'a [T]> {
    match layout.contiguous_offsets() {
        Some((start, end)) if end <= data.len() => Ok(&data[start..end]),
        _ => candle::bail!("{op}: {what} must be contiguous"),
    }
}

/// A kernel's error as the candle error a tensor op returns ([`crate::Error::Kernel`] inside).
pub(crate) fn kernel_error(e: depthkit_kernels::KernelError) -> candle::Error {
    crate::Error::from(e).into()
}
