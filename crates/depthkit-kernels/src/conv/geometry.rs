//! The one description of a convolution's shapes, and how its work is cut into chunks whose
//! im2col matrix stays a bounded size.

use crate::mat::KernelError;

/// Target size, in elements, of one im2col matrix (the images of a batch are processed in
/// chunks of about this many `col` elements; at least one image per chunk).
pub const COL_BUDGET: usize = 1 << 23;

/// Geometry of one convolution: input `[b, c_in, h, w]`, weight `[c_out, c_in, kh, kw]`,
/// square `stride` and zero `padding`, output `[b, c_out, ho, wo]`. Made by
/// [`ConvGeometry::new`], which checks the shapes and derives the output size.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub struct ConvGeometry {
    /// Batch size.
    pub b: usize,
    /// Input channels.
    pub c_in: usize,
    /// Input height.
    pub h: usize,
    /// Input width.
    pub w: usize,
    /// Output channels.
    pub c_out: usize,
    /// Kernel height.
    pub kh: usize,
    /// Kernel width.
    pub kw: usize,
    /// Stride, both directions.
    pub stride: usize,
    /// Zero padding on each side, both directions.
    pub padding: usize,
    /// Output height, `(h + 2p - kh) / stride + 1`.
    pub ho: usize,
    /// Output width, `(w + 2p - kw) / stride + 1`.
    pub wo: usize,
}

impl ConvGeometry {
    /// The geometry of `conv2d(x, w, stride, padding)`.
    ///
    /// # Shapes
    /// `x`: `[b, c_in, h, w]`, `weight`: `[c_out, c_in, kh, kw]`.
    ///
    /// # Errors
    /// If the channel counts differ, `stride` is 0, or the padded input is smaller than the
    /// kernel.
    pub fn new(
        x: (usize, usize, usize, usize),
        weight: (usize, usize, usize, usize),
        stride: usize,
        padding: usize,
    ) -> Result<Self, KernelError> {
        let (b, c_in, h, w) = x;
        let (c_out, c_in_w, kh, kw) = weight;
        if c_in != c_in_w {
            return Err(KernelError::shape(
                "conv2d",
                format!("an input of {c_in_w} channels (the weight's)"),
                format!("{c_in} channels"),
            ));
        }
        if stride == 0 || kh == 0 || kw == 0 {
            return Err(KernelError::shape(
                "conv2d",
                "a positive stride and kernel",
                format!("stride {stride}, kernel {kh}×{kw}"),
            ));
        }
        let (hp, wp) = (h + 2 * padding, w + 2 * padding);
        if hp < kh || wp < kw {
            return Err(KernelError::shape(
                "conv2d",
                format!("a kernel no larger than the padded input {hp}×{wp}"),
                format!("kernel {kh}×{kw}"),
            ));
        }
        let (ho, wo) = ((hp - kh) / stride + 1, (wp - kw) / stride + 1);
        Ok(Self { b, c_in, h, w, c_out, kh, kw, stride, padding, ho, wo })
    }

    /// Rows of the im2col matrix, `c_in · kh · kw`.
    pub fn k(&self) -> usize {
        self.c_in * self.kh * self.kw
    }

    /// Output pixels per image, `ho · wo`.
    pub fn m(&self) -> usize {
        self.ho * self.wo
    }

    /// Multiply-accumulates of the forward pass (the backward costs twice this).
    pub fn macs(&self) -> usize {
        self.b * self.c_out * self.k() * self.m()
    }

    /// Values of the input, `b · c_in · h · w`.
    pub fn input_len(&self) -> usize {
        self.b * self.c_in * self.h * self.w
    }

    /// Values of the weight, `c_out · c_in · kh · kw`.
    pub fn weight_len(&self) -> usize {
        self.c_out * self.k()
    }

    /// Values of the output, `b · c_out · ho · wo`.
    pub fn output_len(&self) -> usize {
        self.b * self.c_out * self.m()
    }

    /// The same convolution over the input zero-padded into `hp × wp` planes (`pad` 0, the
    /// same output).
    pub(crate) fn padded_to(&self, hp: usize, wp: usize) -> Self {
        Self { h: hp, w: wp, padding: 0, ..*self }
    }

    /// The input gradient of a stride-1 convolution with a square kernel read as a stride-1
    /// convolution: of the output gradient, with the flipped, transposed weights and padding
    /// `k − 1 − p` (its output is this convolution's input). `None` for other geometries.
    pub fn transposed_s1(&self) -> Option<Self> {
        if self.stride != 1 || self.padding >= self.kh || self.kh != self.kw {
            return None;
        }
        let t = Self::new(
            (self.b, self.c_out, self.ho, self.wo),
            (self.c_in, self.c_out, self.kh, self.kw),
            1,
            self.kh - 1 - self.padding,
        )
        .ok()?;
        ((t.ho, t.wo) == (self.h, self.w)).then_some(t)
    }

    /// How the work is split so that one im2col matrix stays near [`COL_BUDGET`] elements:
    /// groups of whole images, or, when one image alone is larger, bands of output rows of one
    /// image.
    pub fn chunks(&self) -> Vec<Chunk> {
        let per_image = (self.k() * self.m()).max(1);
        let mut plan = Vec::new();
        if per_image <= COL_BUDGET {
            let nb = (COL_BUDGET / per_image).clamp(1, self.b.max(1));
            let mut n0 = 0;
            while n0 < self.b {
                let nb = nb.min(self.b - n0);
                plan.push(Chunk { n0, nb, oy0: 0, oy1: self.ho });
                n0 += nb;
            }
        } else {
            let rows = (COL_BUDGET / (self.k() * self.wo).max(1)).clamp(1, self.ho.max(1));
            for n0 in 0..self.b {
                let mut oy0 = 0;
                while oy0 < self.ho {
                    let oy1 = (oy0 + rows).min(self.ho);
                    plan.push(Chunk { n0, nb: 1, oy0, oy1 });
                    oy0 = oy1;
                }
            }
        }
        plan
    }

    /// The output positions `lo..hi` along one axis whose input coordinate
    /// `o · stride + tap - padding` lies in `0..len`.
    pub(crate) fn valid(&self, tap: usize, len: usize, out_len: usize) -> (usize, usize) {
        let (s, p) = (self.stride, self.padding);
        let lo = if tap >= p { 0 } else { (p - tap).div_ceil(s) };
        let hi = if len + p > tap { ((len + p - tap - 1) / s + 1).min(out_len) } else { 0 };
        (lo, hi.max(lo))
    }
}

/// Images `n0..n0 + nb`, output rows `oy0..oy1` (all rows unless `nb == 1`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Chunk {
    /// First image.
    pub n0: usize,
    /// Images.
    pub nb: usize,
    /// First output row.
    pub oy0: usize,
    /// One past the last output row.
    pub oy1: usize,
}

impl Chunk {
    /// Output pixels per image in this chunk.
    pub fn m(&self, g: &ConvGeometry) -> usize {
        (self.oy1 - self.oy0) * g.wo
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shapes_are_checked_and_the_output_derived() {
        let g = ConvGeometry::new((2, 3, 15, 10), (5, 3, 7, 7), 2, 3).unwrap();
        assert_eq!((g.ho, g.wo, g.k(), g.m()), (8, 5, 147, 40));
        assert!(ConvGeometry::new((1, 3, 5, 5), (2, 4, 3, 3), 1, 1).is_err());
        assert!(ConvGeometry::new((1, 3, 5, 5), (2, 3, 3, 3), 0, 1).is_err());
        assert!(ConvGeometry::new((1, 3, 5, 5), (2, 3, 9, 9), 1, 1).is_err());
        let t = ConvGeometry::new((2, 4, 9, 7), (6, 4, 3, 3), 1, 1).unwrap().transposed_s1();
        assert_eq!(t.map(|t| (t.c_in, t.c_out, t.ho, t.wo, t.padding)), Some((6, 4, 9, 7, 1)));
    }
}
