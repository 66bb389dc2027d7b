//! `C (+)= A · B`: packed panels, register-blocked micro-kernels, threads over tiles; in f32,
//! or in bf16 on the [`crate::bf16`] engines. One entry point, the [`Gemm`] builder.
//!
//! The loop nest is the usual one for packed GEMM (Goto and van de Geijn): for each block of
//! `nc` columns and each slab of `kc` inner indices, B's slab is packed once into panels of
//! `NR` columns (shared by all threads); the rows are cut into blocks of at most `mc`, and each
//! task packs its block of A into panels of `MR` rows and runs the micro-kernel over every
//! `MR × NR` tile of its part of C. A's block stays in L2 and one B panel in L1 while it is
//! reused across the block's row panels. Partial tiles at the edges go through a small buffer;
//! packing pads with zeros, so the micro-kernels only ever see full tiles. `kc`, `mc` and `nc`
//! come from the caches the CPU reports ([`blocking`], [`cpu::caches`]), not from constants
//! tuned on one machine.
//!
//! Sums run over `k` in order within each slab, slab after slab, so results are deterministic
//! for a given shape and machine and do not depend on the thread count.
//!
//! Files: `blocking.rs` (the blocking per family), `pack.rs` (packing, [`PackedB`],
//! [`Precision`]), `driver.rs` (the loop nest), `kernels.rs` (the micro-kernels).

mod blocking;
mod driver;
pub(crate) mod kernels;
mod pack;

pub use blocking::{blocking, Blocking};
pub use pack::{PackedB, Precision};

use crate::bf16::{self, Engine};
use crate::cpu::{self, Isa};
use crate::mat::{Epilogue, KernelError, MatMut, MatRef, PackB};

/// One matrix product, `C = A · B` by default, described by named options that read at the
/// call site, then run on a right-hand operand:
///
/// ```
/// use depthkit_kernels::{Epilogue, Gemm, MatMut, MatRef, PackedB, Precision};
/// let (a, b) = ([1.0, 2.0, 3.0, 4.0], [5.0, 6.0, 7.0, 8.0]);
/// let (am, bm) = (MatRef::row_major(&a, 2, 2)?, MatRef::row_major(&b, 2, 2)?);
/// let mut c = [1.0; 4];
/// Gemm::new(am).accumulate().run(&bm, MatMut::row_major(&mut c, 2, 2)?)?;
/// assert_eq!(c, [20.0, 23.0, 44.0, 51.0]);
/// // B packed once (a layer's weight), the product into a fresh buffer on this thread:
/// let packed = PackedB::new(bm, Precision::F32);
/// let y = Gemm::new(am).serial().epilogue(&Epilogue::NONE).run_new(&packed)?;
/// assert_eq!(y, [19.0, 22.0, 43.0, 50.0]);
/// # Ok::<(), depthkit_kernels::KernelError>(())
/// ```
///
/// The kernels: by default the best f32 family of this CPU ([`cpu::isa`]) for [`Gemm::run`],
/// and whatever the operand was packed for with [`Gemm::run_packed`] and [`Gemm::run_new`];
/// [`Gemm::precision`], [`Gemm::isa`] or [`Gemm::engine`] choose (the last one given counts).
#[derive(Clone, Copy)]
#[must_use = "a Gemm does nothing until it is run"]
pub struct Gemm<'a> {
    a: MatRef<'a>,
    accumulate: bool,
    parallel: bool,
    epilogue: Epilogue<'a>,
    kernels: Kernels,
}

/// Which kernels a [`Gemm`] asked for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kernels {
    /// Nothing said: f32 on the best family, or what a packed operand was packed for.
    Default,
    /// This precision, resolved for this CPU ([`Precision::resolved`]).
    Precision(Precision),
    /// f32 on this family.
    Isa(Isa),
    /// bf16 on this engine.
    Engine(Engine),
}

/// What a product finally runs on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Route {
    F32(Isa),
    Bf16(Engine),
}

impl Route {
    fn name(self) -> &'static str {
        match self {
            Route::F32(isa) => isa.name(),
            Route::Bf16(_) => "bf16",
        }
    }
}

impl<'a> Gemm<'a> {
    /// A product with `a` on the left: `C = A · B` on rayon's current thread pool, in f32.
    pub fn new(a: MatRef<'a>) -> Self {
        Gemm {
            a,
            accumulate: false,
            parallel: true,
            epilogue: Epilogue::NONE,
            kernels: Kernels::Default,
        }
    }

    /// `C += A · B` instead of `C = A · B`.
    pub fn accumulate(self) -> Self {
        Gemm { accumulate: true, ..self }
    }

    /// On the calling thread only (for callers that already run one product per thread).
    pub fn serial(self) -> Self {
        Gemm { parallel: false, ..self }
    }

    /// Applies `epi` to every value of C once its sum is complete, while its tile is in cache:
    /// `C = act((C +) A·B + bias) · scale + residual`.
    pub fn epilogue(self, epi: &Epilogue<'a>) -> Self {
        Gemm { epilogue: *epi, ..self }
    }

    /// At `precision`: bf16 on this process's engine ([`bf16::engine`]) where it has one, f32
    /// on the best family otherwise. A packed operand must have been packed for the same
    /// (resolved) precision.
    pub fn precision(self, precision: Precision) -> Self {
        Gemm { kernels: Kernels::Precision(precision), ..self }
    }

    /// In f32 on the kernel family `isa` (tests and benchmarks compare families).
    pub fn isa(self, isa: Isa) -> Self {
        Gemm { kernels: Kernels::Isa(isa), ..self }
    }

    /// In bf16 on `engine` (tests and benchmarks compare engines).
    pub fn engine(self, engine: Engine) -> Self {
        Gemm { kernels: Kernels::Engine(engine), ..self }
    }

    /// The kernels for an operand packed on the fly.
    fn route(&self) -> Route {
        match self.kernels {
            Kernels::Default | Kernels::Precision(Precision::F32) => Route::F32(cpu::isa()),
            Kernels::Precision(Precision::Bf16) => match bf16::engine() {
                Some(e) => Route::Bf16(e),
                None => Route::F32(cpu::isa()),
            },
            Kernels::Isa(isa) => Route::F32(isa),
            Kernels::Engine(e) => Route::Bf16(e),
        }
    }

    /// The kernels for `b`, which must be those it was packed for.
    fn route_packed(&self, b: &PackedB) -> Result<Route, KernelError> {
        // Any engine reads the bf16 packing; one exists where something was packed for bf16
        // (else the bf16 driver reports that there is none).
        let own = match b.bf16 {
            Some(_) => Route::Bf16(bf16::engine().unwrap_or(Engine::Avx512Bf16)),
            None => Route::F32(b.isa),
        };
        let asked = match self.kernels {
            Kernels::Default => own,
            Kernels::Precision(p) if p.resolved() == b.precision() => own,
            Kernels::Precision(_) => self.route(),
            Kernels::Isa(isa) => Route::F32(isa),
            Kernels::Engine(e) => Route::Bf16(e),
        };
        match (own, asked) {
            (Route::F32(p), Route::F32(q)) if p == q => Ok(asked),
            (Route::Bf16(_), Route::Bf16(_)) => Ok(asked),
            _ => Err(KernelError::PackedFor { packed: own.name(), asked: asked.name() }),
        }
    }

    /// `C (+)= A · B` for a right-hand operand that packs itself as the product reaches it: a
    /// [`MatRef`] (any strides, so a transposed operand needs no copy) or an implicit matrix
    /// ([`PackB`]).
    ///
    /// # Errors
    /// If `A` is `m × k` and `B` is not `k × n` or `C` not `m × n`, if the epilogue does not fit
    /// C, or if the kernels asked for cannot run on this CPU.
    pub fn run<B: PackB>(&self, b: &B, c: MatMut<'_>) -> Result<(), KernelError> {
        let epi = &self.epilogue;
        match self.route() {
            Route::F32(isa) => driver::check_and_run(
                isa,
                self.a,
                &pack::OnTheFly(b),
                c,
                self.accumulate,
                self.parallel,
                epi,
            ),
            Route::Bf16(e) => {
                bf16::run(e, self.a, &bf16::OnTheFly(b), c, self.accumulate, self.parallel, epi)
            }
        }
    }

    /// `C (+)= A · B` with B packed beforehand ([`PackedB`]), at the precision it was packed for.
    ///
    /// # Errors
    /// As [`Gemm::run`], and if the kernels asked for are not those `b` was packed for.
    pub fn run_packed(&self, b: &PackedB, c: MatMut<'_>) -> Result<(), KernelError> {
        let epi = &self.epilogue;
        match (self.route_packed(b)?, &b.bf16) {
            (Route::Bf16(e), Some(p)) => {
                bf16::run(e, self.a, p, c, self.accumulate, self.parallel, epi)
            }
            _ => driver::check_and_run(b.isa, self.a, b, c, self.accumulate, self.parallel, epi),
        }
    }

    /// `A · B` with B packed beforehand, then the epilogue, into a new row-major `m × n`
    /// matrix. In f32 the buffer is never zero-filled (the product writes every value once):
    /// one pass over the output less than [`Gemm::run_packed`] on a zeroed buffer. Does not
    /// accumulate.
    ///
    /// # Errors
    /// As [`Gemm::run_packed`].
    pub fn run_new(&self, b: &PackedB) -> Result<Vec<f32>, KernelError> {
        let (m, n) = (self.a.rows, b.n);
        let this = Gemm { accumulate: false, ..*self };
        match this.route_packed(b)? {
            Route::Bf16(_) => {
                let mut c = vec![0f32; m * n];
                this.run_packed(b, MatMut::row_major(&mut c, m, n)?)?;
                Ok(c)
            }
            Route::F32(_) => driver::run_new(self.a, b, self.parallel, &self.epilogue),
        }
    }
}
