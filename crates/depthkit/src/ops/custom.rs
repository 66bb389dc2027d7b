//! What the custom ops share: the slice a layout describes, a CPU tensor's data, and kernel
//! errors as candle's.

use candle::{Tensor, WithDType};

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

/// Runs `f` on the contiguous data of a CPU tensor.
///
/// # Errors
/// If the tensor is not on the CPU, not of dtype `T` or not contiguous.
pub(crate) fn with_cpu_slice<T: WithDType, R>(
    t: &Tensor,
    f: impl FnOnce(&[T]) -> R,
) -> candle::Result<R> {
    let (storage, layout) = t.storage_and_layout();
    let candle::Storage::Cpu(cpu) = &*storage else { candle::bail!("expected a CPU tensor") };
    let data = cpu.as_slice::<T>()?;
    match layout.contiguous_offsets() {
        Some((start, end)) if end <= data.len() => Ok(f(&data[start..end])),
        _ => candle::bail!("expected a contiguous tensor"),
    }
}
