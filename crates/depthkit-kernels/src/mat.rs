//! The floor every product driver stands on: strided f32 matrix views ([`MatRef`], [`MatMut`]),
//! right-hand operands that pack themselves ([`PackB`]), what a product applies to its output
//! ([`Epilogue`], [`Bias`], [`Act`]) and the one error type of the kernels ([`KernelError`]).
//!
//! `gemm`, the bf16 engines, the convolution kernels and the shared tile code all import these
//! types from here, and this module imports none of them.

use std::fmt;

/// What a kernel refuses: operands that do not fit together, or work this CPU cannot do.
#[derive(Debug, Clone, PartialEq, Eq)]
#[non_exhaustive]
pub enum KernelError {
    /// An operand, view or buffer whose shape or length does not fit the operation `op`.
    Shape {
        /// The operation or the operand, e.g. `gemm` or `matrix view`.
        op: &'static str,
        /// What it needs.
        expected: String,
        /// What it was given.
        got: String,
    },
    /// Kernels this CPU, OS or build cannot run, or a combination they do not implement.
    Unsupported {
        /// What is not supported.
        what: String,
    },
    /// A packed operand used with arithmetic it was not packed for.
    PackedFor {
        /// The kernels it was packed for, e.g. `avx512` or `bf16`.
        packed: &'static str,
        /// The kernels the product was asked to run on.
        asked: &'static str,
    },
}

impl KernelError {
    /// A [`KernelError::Shape`].
    pub(crate) fn shape(
        op: &'static str,
        expected: impl Into<String>,
        got: impl Into<String>,
    ) -> Self {
        KernelError::Shape { op, expected: expected.into(), got: got.into() }
    }

    /// A [`KernelError::Unsupported`].
    pub(crate) fn unsupported(what: impl Into<String>) -> Self {
        KernelError::Unsupported { what: what.into() }
    }
}

impl fmt::Display for KernelError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            KernelError::Shape { op, expected, got } => {
                write!(f, "{op}: expected {expected}, got {got}")
            }
            KernelError::Unsupported { what } => write!(f, "not supported here: {what}"),
            KernelError::PackedFor { packed, asked } => {
                write!(f, "gemm: B was packed for the {packed} kernels, not {asked}")
            }
        }
    }
}

impl std::error::Error for KernelError {}

/// A read-only strided f32 matrix: element `(i, j)` is `data[i·row_stride + j·col_stride]`.
#[derive(Clone, Copy)]
pub struct MatRef<'a> {
    pub(crate) data: &'a [f32],
    pub(crate) rows: usize,
    pub(crate) cols: usize,
    pub(crate) rs: usize,
    pub(crate) cs: usize,
}

/// A mutable row-major f32 matrix with a row stride (`ld ≥ cols`).
pub struct MatMut<'a> {
    pub(crate) data: &'a mut [f32],
    pub(crate) rows: usize,
    pub(crate) cols: usize,
    pub(crate) ld: usize,
}

fn last_index(rows: usize, cols: usize, rs: usize, cs: usize) -> Option<usize> {
    if rows == 0 || cols == 0 {
        return Some(0);
    }
    (rows - 1).checked_mul(rs)?.checked_add((cols - 1).checked_mul(cs)?)
}

impl<'a> MatRef<'a> {
    /// A `rows × cols` view with the given strides (in elements).
    ///
    /// # Errors
    /// If the last element lies outside `data`.
    pub fn new(
        data: &'a [f32],
        rows: usize,
        cols: usize,
        row_stride: usize,
        col_stride: usize,
    ) -> Result<Self, KernelError> {
        match last_index(rows, cols, row_stride, col_stride) {
            Some(last) if rows == 0 || cols == 0 || last < data.len() => {
                Ok(MatRef { data, rows, cols, rs: row_stride, cs: col_stride })
            }
            _ => Err(KernelError::shape(
                "matrix view",
                format!("a view inside {} elements", data.len()),
                format!("{rows}×{cols} with strides ({row_stride}, {col_stride})"),
            )),
        }
    }

    /// A contiguous row-major `rows × cols` matrix.
    ///
    /// # Errors
    /// If `data` is shorter than `rows · cols`.
    pub fn row_major(data: &'a [f32], rows: usize, cols: usize) -> Result<Self, KernelError> {
        MatRef::new(data, rows, cols, cols, 1)
    }

    /// The transpose (a view; nothing is copied).
    pub fn t(self) -> Self {
        MatRef { data: self.data, rows: self.cols, cols: self.rows, rs: self.cs, cs: self.rs }
    }

    /// Rows.
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// Columns.
    pub fn cols(&self) -> usize {
        self.cols
    }

    /// Row `i`, columns `j..j+len`, as a slice when columns are contiguous.
    #[inline(always)]
    pub fn row_slice(&self, i: usize, j: usize, len: usize) -> Option<&'a [f32]> {
        (self.cs == 1 || len <= 1).then(|| &self.data[i * self.rs + j..][..len])
    }

    /// Element `(i, j)` (bounds-checked).
    #[inline(always)]
    pub fn at(&self, i: usize, j: usize) -> f32 {
        self.data[i * self.rs + j * self.cs]
    }
}

impl<'a> MatMut<'a> {
    /// A row-major `rows × cols` matrix whose rows start `ld` elements apart.
    ///
    /// # Errors
    /// If `ld < cols` or the last element lies outside `data`.
    pub fn new(
        data: &'a mut [f32],
        rows: usize,
        cols: usize,
        ld: usize,
    ) -> Result<Self, KernelError> {
        let fits = rows == 0 || cols == 0 || (rows - 1) * ld + cols <= data.len();
        if ld < cols || !fits {
            return Err(KernelError::shape(
                "output matrix",
                format!(
                    "a row stride of at least {cols} and a view inside {} elements",
                    data.len()
                ),
                format!("{rows}×{cols} with row stride {ld}"),
            ));
        }
        Ok(MatMut { data, rows, cols, ld })
    }

    /// A contiguous row-major `rows × cols` matrix.
    ///
    /// # Errors
    /// If `data` is shorter than `rows · cols`.
    pub fn row_major(data: &'a mut [f32], rows: usize, cols: usize) -> Result<Self, KernelError> {
        MatMut::new(data, rows, cols, cols)
    }

    /// Rows.
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// Columns.
    pub fn cols(&self) -> usize {
        self.cols
    }
}

/// A right-hand operand that packs itself: implicit matrices (a convolution's im2col matrix,
/// say) never need to exist in memory.
pub trait PackB: Sync {
    /// Rows (the inner dimension `k`).
    fn rows(&self) -> usize;
    /// Columns (`n`).
    fn cols(&self) -> usize;
    /// Fills one panel: `dst[p·nr + j] = B[p0 + p, j0 + j]` for `p < kc`, `j < live`, and
    /// zero for `live ≤ j < nr`. `dst` holds exactly `kc · nr` values.
    fn pack_panel(&self, p0: usize, kc: usize, j0: usize, live: usize, nr: usize, dst: &mut [f32]);
}

impl PackB for MatRef<'_> {
    fn rows(&self) -> usize {
        self.rows
    }

    fn cols(&self) -> usize {
        self.cols
    }

    fn pack_panel(&self, p0: usize, kc: usize, j0: usize, live: usize, nr: usize, dst: &mut [f32]) {
        if self.rs == 1 && self.cs != 1 {
            // Columns are contiguous (a transposed operand such as a weight or the keys):
            // read each column once and scatter it down the panel, which stays in L1.
            if live < nr {
                dst.fill(0.0);
            }
            for j in 0..live {
                let col = &self.data[(j0 + j) * self.cs + p0..][..kc];
                for (p, v) in col.iter().enumerate() {
                    dst[p * nr + j] = *v;
                }
            }
            return;
        }
        for p in 0..kc {
            let out = &mut dst[p * nr..(p + 1) * nr];
            let row = (p0 + p) * self.rs;
            if self.cs == 1 {
                out[..live].copy_from_slice(&self.data[row + j0..row + j0 + live]);
            } else {
                for (j, o) in out[..live].iter_mut().enumerate() {
                    *o = self.data[row + (j0 + j) * self.cs];
                }
            }
            out[live..].fill(0.0);
        }
    }
}

/// What happens to each value of C once its sum is complete, while the tile is still in cache:
/// `C[i, j] = act(C[i, j] + bias) · scale[j] + residual[i, j]`, the bias one value per column
/// (a linear layer) or per row (a convolution's output channels). Saves the passes over C that
/// separate ops would make (a transformer's LayerScale and residual add are the last two).
/// (Applied by `tile`, which holds the vectorised code.)
#[derive(Debug, Clone, Copy, Default)]
pub struct Epilogue<'a> {
    /// Added first.
    pub bias: Bias<'a>,
    /// Applied after the bias.
    pub act: Act,
    /// Then multiplied in, one value per column.
    pub scale: Option<&'a [f32]>,
    /// Then added: a row-major matrix the shape of C with this row stride.
    pub residual: Option<(&'a [f32], usize)>,
}

/// The bias of an [`Epilogue`].
#[derive(Debug, Clone, Copy, Default)]
pub enum Bias<'a> {
    /// None.
    #[default]
    None,
    /// `bias[j]` added to column `j` (length: the columns of C).
    Columns(&'a [f32]),
    /// `bias[i]` added to row `i` (length: the rows of C).
    Rows(&'a [f32]),
}

/// An element-wise activation applied by an [`Epilogue`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum Act {
    /// The identity.
    #[default]
    None,
    /// `max(x, 0)`.
    Relu,
    /// The exact (erf) GELU of [`crate::activation::gelu_erf_in_place`].
    GeluErf,
}

impl Epilogue<'_> {
    /// Nothing to do.
    pub const NONE: Epilogue<'static> =
        Epilogue { bias: Bias::None, act: Act::None, scale: None, residual: None };

    pub(crate) fn is_identity(&self) -> bool {
        matches!(self.bias, Bias::None)
            && self.act == Act::None
            && self.scale.is_none()
            && self.residual.is_none()
    }

    /// Checks that the bias, scale and residual fit an `m × n` output.
    pub(crate) fn check(&self, m: usize, n: usize) -> Result<(), KernelError> {
        let bias = match self.bias {
            Bias::None => None,
            Bias::Columns(b) => Some((b.len(), n, "columns")),
            Bias::Rows(b) => Some((b.len(), m, "rows")),
        };
        if let Some((len, want, what)) = bias {
            if len != want {
                return Err(KernelError::shape(
                    "epilogue bias",
                    format!("{want} values (the output's {what})"),
                    format!("{len}"),
                ));
            }
        }
        if let Some(s) = self.scale {
            if s.len() != n {
                return Err(KernelError::shape(
                    "epilogue scale",
                    format!("{n} values (the output's columns)"),
                    format!("{}", s.len()),
                ));
            }
        }
        if let Some((r, ld)) = self.residual {
            let fits = m == 0 || n == 0 || (ld >= n && (m - 1) * ld + n <= r.len());
            if !fits {
                return Err(KernelError::shape(
                    "epilogue residual",
                    format!("a {m}×{n} matrix"),
                    format!("{} values with row stride {ld}", r.len()),
                ));
            }
        }
        Ok(())
    }
}
