//! GFLOP/s of each micro-kernel family on the shapes depthkit's models run, against the
//! machine's measured FMA peak. `cargo bench -p depthkit-kernels --bench gemm [FAMILY...]`
//! (families: bf16, avx512, avx2, portable; all by default; `model`: only V2-Small's products;
//! `best`: each kernel's fastest call instead of the median).
//! Set RAYON_NUM_THREADS to compare thread counts. With one thread every time is the calling
//! thread's CPU time (`peak::thread_seconds`), so that other processes on a shared machine do
//! not count; with more, wall-clock time. The share of peak of each timed call is against a
//! short FMA-peak probe run right before it (`peak::PeakProbe`), and the tables give medians.

use depthkit_kernels::cpu::{self, Isa};
use depthkit_kernels::peak::{thread_seconds, PeakProbe};
use depthkit_kernels::{Gemm, MatMut, MatRef};

/// Seconds on the clock the bench times with: the thread's CPU time on one thread, wall-clock
/// time on several.
fn clock() -> f64 {
    use std::sync::OnceLock;
    static ORIGIN: OnceLock<std::time::Instant> = OnceLock::new();
    if rayon::current_num_threads() == 1 {
        thread_seconds()
    } else {
        ORIGIN.get_or_init(std::time::Instant::now).elapsed().as_secs_f64()
    }
}

/// Tokens of Depth Anything V2-Small at 518×686: the class token and 37 × 49 patches.
const TOKENS: usize = 1 + 37 * 49;

/// (name, m, k, n, B transposed, times per forward): the products of one V2-Small forward at
/// 518×686 (12 layers; attention per head, 6 heads), B transposed for the linears as in
/// `x·Wᵀ`.
const MODEL: &[(&str, usize, usize, usize, bool, usize)] = &[
    ("qkv 1814×384·384×1152", TOKENS, 384, 1152, true, 12),
    ("attn out 1814×384·384×384", TOKENS, 384, 384, true, 12),
    ("fc1 1814×384·384×1536", TOKENS, 384, 1536, true, 12),
    ("fc2 1814×1536·1536×384", TOKENS, 1536, 384, true, 12),
    ("head q·kᵀ 1814×64·64×1814", TOKENS, 64, TOKENS, true, 72),
    ("head p·v 1814×1814·1814×64", TOKENS, TOKENS, 64, false, 72),
];

/// (name, m, k, n, B transposed): other products, the conv im2col ones of the U-Net and the
/// DPT head, one 256-row block of attention, a square one.
const SHAPES: &[(&str, usize, usize, usize, bool)] = &[
    ("attn block qkᵀ 256×64·64×1814", 256, 64, TOKENS, true),
    ("attn block pv 256×1814·1814×64", 256, TOKENS, 64, false),
    ("conv 3×3 64→64 @ 128² (W·col)", 64, 576, 16384, false),
    ("conv 3×3 256→256 @ 74×98 (W·col)", 256, 2304, 7252, false),
    ("square 1024", 1024, 1024, 1024, false),
    ("unet dW 1536→512 @32² b2 (g·colᵀ)", 512, 2048, 13824, false),
    ("unet dW 3072→1024 @16² b2 (g·colᵀ)", 1024, 512, 27648, false),
    ("unet dx 3072→1024 @16² b2 (Wᵀ·col)", 3072, 9216, 512, false),
    ("unet 1024→1024 @16² b2 (W·col)", 1024, 9216, 512, false),
];

/// Whether the tables give each kernel's fastest call instead of the median (argument `best`).
static BEST: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Medians over the timed calls of one kernel: seconds, the FLOPs of a call, and the share
/// of the FMA peak measured right before each call.
#[derive(Clone, Copy)]
struct Timed {
    secs: f64,
    flops: f64,
    share: f64,
}

impl Timed {
    /// `parts` run `times` times each: the seconds and FLOPs add up, and the share is the
    /// FLOPs over the time each part would take at its own share.
    fn total(parts: &[(Timed, usize)]) -> Timed {
        let secs = parts.iter().map(|(t, n)| t.secs * *n as f64).sum();
        let flops: f64 = parts.iter().map(|(t, n)| t.flops * *n as f64).sum();
        let at_peak: f64 = parts.iter().map(|(t, n)| t.flops * *n as f64 / t.share).sum();
        Timed { secs, flops, share: flops / at_peak }
    }

    fn print(&self, name: &str) {
        let gf = self.flops / self.secs / 1e9;
        println!("{name:<40} {:>9.2} {gf:>9.1} {:>6.0}%", self.secs * 1e3, 100.0 * self.share);
    }
}

fn header(title: &str) {
    println!("{title:<40} {:>9} {:>9} {:>7}", "ms", "GFLOP/s", "% peak");
}

/// One warm-up call, then `reps` timed calls of `run` (`flops` each), each right after a run
/// of `probe`.
fn measure(reps: usize, flops: f64, probe: &PeakProbe, mut run: impl FnMut()) -> Timed {
    run();
    let (mut secs, mut shares) = (Vec::new(), Vec::new());
    for _ in 0..reps {
        let peak = probe.gflops();
        let t = clock();
        run();
        let dt = clock() - t;
        secs.push(dt);
        shares.push(flops / dt / 1e9 / peak.max(1e-9));
    }
    // The median, or with `best` the fastest call (other processes only ever slow one down).
    let best = BEST.load(std::sync::atomic::Ordering::Relaxed);
    let pick = |v: &mut Vec<f64>, low: bool| {
        v.sort_by(f64::total_cmp);
        match (best, low) {
            (false, _) => v[v.len() / 2],
            (true, true) => v[0],
            (true, false) => v[v.len() - 1],
        }
    };
    Timed { secs: pick(&mut secs, true), flops, share: pick(&mut shares, false) }
}

/// [`measure`] of `product(A, B, C)` on one `m × k · k × n` shape (B given transposed with
/// `bt`).
fn time_shape(
    (m, k, n, bt): (usize, usize, usize, bool),
    reps: usize,
    probe: &PeakProbe,
    product: impl Fn(MatRef<'_>, MatRef<'_>, MatMut<'_>),
) -> Timed {
    let a: Vec<f32> = (0..m * k).map(|i| ((i % 97) as f32 - 48.0) / 97.0).collect();
    let b: Vec<f32> = (0..k * n).map(|i| ((i % 89) as f32 - 44.0) / 89.0).collect();
    let mut c = vec![0f32; m * n];
    let am = MatRef::row_major(&a, m, k).unwrap();
    let bm = if bt {
        MatRef::row_major(&b, n, k).unwrap().t()
    } else {
        MatRef::row_major(&b, k, n).unwrap()
    };
    let flops = 2.0 * (m * k * n) as f64;
    measure(reps, flops, probe, || product(am, bm, MatMut::row_major(&mut c, m, n).unwrap()))
}

/// One warm-up call, then the median of `reps` timed calls, in seconds.
fn median_seconds(reps: usize, mut run: impl FnMut()) -> f64 {
    run();
    let mut times: Vec<f64> = (0..reps)
        .map(|_| {
            let t = clock();
            run();
            clock() - t
        })
        .collect();
    times.sort_by(f64::total_cmp);
    times[times.len() / 2]
}

fn main() {
    // Optional arguments name the families to run (`bf16` or `amx`: the bf16 engine, AMX or
    // AVX512-BF16; `avx512`, `avx2`, `portable`) or
    // `epilogue` (the cost of fused bias/GELU/residual on a prepacked ViT-S fc1), `linears`
    // (the prepacked ViT-S linears), `conv` (the direct stride-1 convolution and its weight
    // gradient on the U-Net's and the DPT head's 3×3 layers).
    // `shape=TEXT` keeps the bf16 section's shapes whose name contains TEXT (for A/B runs).
    let args: Vec<String> = std::env::args().skip(1).filter(|a| !a.starts_with('-')).collect();
    let (shapes, mut only): (Vec<String>, Vec<String>) =
        args.into_iter().partition(|a| a.starts_with("shape="));
    let shape_wanted =
        |name: &str| shapes.is_empty() || shapes.iter().any(|s| name.contains(&s[6..]));
    let model_only = only.iter().any(|a| a == "model");
    BEST.store(only.iter().any(|a| a == "best"), std::sync::atomic::Ordering::Relaxed);
    only.retain(|a| a != "model" && a != "best");
    if model_only && only.is_empty() {
        only = ["avx512", "avx2", "portable"].map(String::from).to_vec();
    }
    let wanted = |name: &str| only.is_empty() || only.iter().any(|o| name.starts_with(o.as_str()));
    let threads = rayon::current_num_threads();
    let timing = if threads == 1 { "CPU time of the thread" } else { "wall-clock" };
    println!(
        "threads: {threads} ({timing}); detected: {}; splits 512-bit: {}",
        cpu::isa().name(),
        cpu::splits_512()
    );
    let c = cpu::caches();
    println!(
        "caches ({}): L1d {} KiB {}-way, L2 {} KiB, L3 {:.1} MiB per core",
        c.source,
        c.l1d >> 10,
        c.l1d_ways,
        c.l2 >> 10,
        c.l3_per_core as f64 / (1 << 20) as f64
    );
    if let Some(engine) =
        depthkit_kernels::bf16::engine().filter(|_| wanted("amx") || wanted("bf16"))
    {
        let bl = depthkit_kernels::bf16::blocking();
        println!(
            "\nbf16 on {} (inputs rounded to bf16, f32 accumulation; KC {} MC {} NC {})",
            engine.name(),
            bl.kc,
            bl.mc,
            bl.nc
        );
        header("shape (% of the f32 FMA peak)");
        let probe = PeakProbe::new(cpu::isa(), 10);
        let model = MODEL.iter().map(|&(name, m, k, n, bt, _)| (name, m, k, n, bt));
        for (name, m, k, n, bt) in model.chain(SHAPES.iter().copied()) {
            if !shape_wanted(name) {
                continue;
            }
            time_shape((m, k, n, bt), 7, &probe, |a, b, c| {
                Gemm::new(a).engine(engine).run(&b, c).unwrap()
            })
            .print(name);
        }
    }
    if wanted(cpu::isa().name()) {
        model_as_run();
    }
    if wanted("epilogue") {
        epilogues();
    }
    if wanted("linears") {
        linears();
    }
    if wanted("conv") {
        convs();
    }
    for isa in [Isa::Avx512, Isa::Avx2Fma, Isa::Portable] {
        if !cpu::supported(isa) || !wanted(isa.name()) {
            continue;
        }
        let probe = PeakProbe::new(isa, 10);
        let bl = depthkit_kernels::gemm::blocking(isa);
        println!(
            "\n{} (FMA peak {:.0} GFLOP/s; {}×{} tile, KC {} MC {} NC {})",
            isa.name(),
            depthkit_kernels::peak::fma_peak_gflops(isa, 300),
            bl.mr,
            bl.nr,
            bl.kc,
            bl.mc,
            bl.nc
        );
        header("V2-Small 518×686 (B packed per call)");
        let reps = if isa == Isa::Portable { 3 } else { 7 };
        let product =
            |a: MatRef<'_>, b: MatRef<'_>, c: MatMut<'_>| Gemm::new(a).isa(isa).run(&b, c).unwrap();
        let mut parts = Vec::new();
        for &(name, m, k, n, bt, times) in MODEL {
            let t = time_shape((m, k, n, bt), reps, &probe, product);
            t.print(name);
            parts.push((t, times));
        }
        Timed::total(&parts[..4]).print("linears per forward");
        Timed::total(&parts[4..]).print("attention per forward");
        Timed::total(&parts).print("all per forward");
        if model_only {
            continue;
        }
        header("other shapes");
        for &(name, m, k, n, bt) in SHAPES {
            time_shape((m, k, n, bt), reps, &probe, product).print(name);
        }
    }
}

/// Query rows per attention block as `depthkit::ops::attention::fused_rows` picks them: the
/// `rows × t` scores in a third of L2, at most a quarter of the rows per thread, rounded to
/// whole panels of `mr` rows.
fn attention_rows(t: usize, mr: usize) -> usize {
    let by_cache = cpu::caches().l2 / 3 / (4 * t.max(1));
    let per_thread = t.div_ceil(4 * rayon::current_num_threads().max(1));
    ((by_cache.min(per_thread) + mr / 2) / mr).max(1) * mr
}

/// Which products of an attention layer [`attention_layer`] runs.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Stage {
    /// The scores `Q·Kᵀ` only.
    Scores,
    /// `P·V` only (on whatever the scores buffer holds).
    Values,
    /// Both, with the softmax exponentials and the rows' normalisation between and after.
    All,
}

thread_local! {
    static SCORES: std::cell::RefCell<(Vec<f32>, Vec<f32>)> =
        const { std::cell::RefCell::new((Vec::new(), Vec::new())) };
}

/// One V2-Small attention layer as `ops::attention::fused_qkv_f32` runs it: for each block of
/// `rows` query rows (blocks spread over the pool), every head's scores against Kᵀ packed
/// once, exponentials, `P·V` against V packed once into the merged output.
fn attention_layer(
    stage: Stage,
    x: &[f32],
    heads: &[(depthkit_kernels::PackedB, depthkit_kernels::PackedB)],
    rows: usize,
    out: &mut [f32],
) {
    use rayon::prelude::*;
    let (t, d, hd) = (TOKENS, 384, 64);
    let block = |(blk, o): (usize, &mut [f32])| {
        SCORES.with(|buf| {
            let (scores, inv) = &mut *buf.borrow_mut();
            let (r0, n) = (blk * rows, rows.min(t - blk * rows));
            scores.resize(n * t, 0.0);
            inv.resize(n, 1.0);
            for (h, (kt, v)) in heads.iter().enumerate() {
                if stage != Stage::Values {
                    let q = MatRef::new(&x[r0 * 3 * d + h * hd..], n, hd, 3 * d, 1).unwrap();
                    let s = MatMut::row_major(&mut scores[..n * t], n, t).unwrap();
                    Gemm::new(q).serial().run_packed(kt, s).unwrap();
                }
                if stage == Stage::All {
                    depthkit_kernels::softmax::exp_rows(scores, t, 0.125, inv);
                }
                if stage != Stage::Scores {
                    let p = MatRef::row_major(&scores[..n * t], n, t).unwrap();
                    let om = MatMut::new(&mut o[h * hd..], n, hd, d).unwrap();
                    Gemm::new(p).serial().run_packed(v, om).unwrap();
                }
                if stage == Stage::All {
                    for (row, s) in o.chunks_mut(d).zip(inv.iter()) {
                        row[h * hd..(h + 1) * hd].iter_mut().for_each(|v| *v *= s);
                    }
                }
            }
        })
    };
    // On one thread, the calling thread's (whose CPU clock times it), not the pool's.
    if rayon::current_num_threads() == 1 {
        out.chunks_mut(rows * d).enumerate().for_each(block);
    } else {
        out.par_chunks_mut(rows * d).enumerate().for_each(block);
    }
}

/// V2-Small's products as the model runs them, on this process's family ([`cpu::isa`];
/// `DEPTHKIT_ISA` picks another): the linears on weights packed once, attention in blocks of
/// query rows on Kᵀ and V packed once per head ([`attention_layer`]).
fn model_as_run() {
    use depthkit_kernels::{PackedB, Precision};
    let isa = cpu::isa();
    let probe = PeakProbe::new(isa, 10);
    let mr = depthkit_kernels::gemm::blocking(isa).mr;
    let rows = attention_rows(TOKENS, mr);
    println!(
        "\n{} (FMA peak {:.0} GFLOP/s): V2-Small 518×686 as the model runs it",
        isa.name(),
        depthkit_kernels::peak::fma_peak_gflops(isa, 300)
    );
    header("weights, Kᵀ and V packed once");
    let mut linears = Vec::new();
    for &(name, m, k, n, _, times) in &MODEL[..4] {
        let a: Vec<f32> = (0..m * k).map(|i| ((i % 97) as f32 - 48.0) / 97.0).collect();
        let b: Vec<f32> = (0..k * n).map(|i| ((i % 89) as f32 - 44.0) / 89.0).collect();
        let am = MatRef::row_major(&a, m, k).unwrap();
        let packed = PackedB::new(MatRef::row_major(&b, n, k).unwrap().t(), Precision::F32);
        let mut c = vec![0f32; m * n];
        let t = measure(9, 2.0 * (m * k * n) as f64, &probe, || {
            Gemm::new(am).run_packed(&packed, MatMut::row_major(&mut c, m, n).unwrap()).unwrap()
        });
        t.print(name);
        linears.push((t, times));
    }
    let (t, d, hd) = (TOKENS, 384, 64);
    let x: Vec<f32> = (0..t * 3 * d).map(|i| ((i % 97) as f32 - 48.0) / 388.0).collect();
    let heads: Vec<(PackedB, PackedB)> = (0..d / hd)
        .map(|h| {
            let k = MatRef::new(&x[d + h * hd..], t, hd, 3 * d, 1).unwrap();
            let v = MatRef::new(&x[2 * d + h * hd..], t, hd, 3 * d, 1).unwrap();
            (PackedB::new(k.t(), Precision::F32), PackedB::new(v, Precision::F32))
        })
        .collect();
    let mut out = vec![0f32; t * d];
    let flops = 2.0 * (t * t * d) as f64;
    let mut time = |stage, flops| {
        measure(7, flops, &probe, || attention_layer(stage, &x, &heads, rows, &mut out))
    };
    let qk = time(Stage::Scores, flops);
    let pv = time(Stage::Values, flops);
    let all = time(Stage::All, 2.0 * flops);
    qk.print(&format!("attn q·kᵀ, 6 heads, {rows}-row blocks"));
    pv.print(&format!("attn p·v, 6 heads, {rows}-row blocks"));
    all.print("attn q·kᵀ, softmax, p·v, 6 heads");
    let attention = [(qk, 12), (pv, 12)];
    Timed::total(&linears).print("linears per forward");
    Timed::total(&attention).print("attention products per forward");
    Timed::total(&[(all, 12)]).print("attention + softmax per forward");
    Timed::total(&[linears.as_slice(), &attention].concat()).print("all products per forward");
}

/// The prepacked fc1 product of ViT-S (1815 × 384 · 384 × 1536) with each fused epilogue, and
/// the same GELU as a separate pass, to show what each costs.
fn epilogues() {
    use depthkit_kernels::{Act, Bias, Epilogue, PackedB, Precision};
    let (m, k, n) = (1815, 384, 1536);
    let a: Vec<f32> = (0..m * k).map(|i| ((i % 97) as f32 - 48.0) / 97.0).collect();
    let b: Vec<f32> = (0..k * n).map(|i| ((i % 89) as f32 - 44.0) / 89.0).collect();
    let bias: Vec<f32> = (0..n).map(|i| (i % 7) as f32 / 7.0).collect();
    let residual = vec![0.5f32; m * n];
    let am = MatRef::row_major(&a, m, k).unwrap();
    let packed = PackedB::new(MatRef::row_major(&b, n, k).unwrap().t(), Precision::F32);
    let mut c = vec![0f32; m * n];
    println!("\nfused epilogues on fc1 {m}×{k}·{k}×{n} (prepacked, {})", cpu::isa().name());
    println!("{:<36} {:>9} {:>9}", "epilogue", "ms", "GFLOP/s");
    let cases: [(&str, Epilogue<'_>); 4] = [
        ("none", Epilogue::NONE),
        ("bias", Epilogue { bias: Bias::Columns(&bias), ..Epilogue::NONE }),
        (
            "bias + GELU",
            Epilogue { bias: Bias::Columns(&bias), act: Act::GeluErf, ..Epilogue::NONE },
        ),
        (
            "bias + scale + residual",
            Epilogue {
                bias: Bias::Columns(&bias),
                scale: Some(&bias),
                residual: Some((&residual, n)),
                ..Epilogue::NONE
            },
        ),
    ];
    for (name, epi) in cases {
        let med = median_seconds(7, || {
            let cm = MatMut::row_major(&mut c, m, n).unwrap();
            Gemm::new(am).epilogue(&epi).run_packed(&packed, cm).unwrap()
        });
        println!("{name:<36} {:>9.2} {:>9.1}", med * 1e3, 2.0 * (m * k * n) as f64 / med / 1e9);
    }
    let bias_only = Epilogue { bias: Bias::Columns(&bias), ..Epilogue::NONE };
    let med = median_seconds(7, || {
        use rayon::prelude::*;
        let cm = MatMut::row_major(&mut c, m, n).unwrap();
        Gemm::new(am).epilogue(&bias_only).run_packed(&packed, cm).unwrap();
        c.par_chunks_mut(n * 16).for_each(depthkit_kernels::activation::gelu_erf_in_place)
    });
    let name = "bias, then GELU as a separate pass";
    println!("{name:<36} {:>9.2} {:>9.1}", med * 1e3, 2.0 * (m * k * n) as f64 / med / 1e9);
}

/// The ViT-S linears with B prepacked, as the model runs them.
fn linears() {
    use depthkit_kernels::{PackedB, Precision};
    println!("\nprepacked ViT-S linears ({})", cpu::isa().name());
    for (name, m, k, n) in [
        ("fc1", TOKENS, 384, 1536),
        ("fc2", TOKENS, 1536, 384),
        ("qkv", TOKENS, 384, 1152),
        ("dense", TOKENS, 384, 384),
    ] {
        let a: Vec<f32> = (0..m * k).map(|i| ((i % 97) as f32 - 48.0) / 97.0).collect();
        let b: Vec<f32> = (0..k * n).map(|i| ((i % 89) as f32 - 44.0) / 89.0).collect();
        let am = MatRef::row_major(&a, m, k).unwrap();
        let packed = PackedB::new(MatRef::row_major(&b, n, k).unwrap().t(), Precision::F32);
        let mut c = vec![0f32; m * n];
        let med = median_seconds(9, || {
            Gemm::new(am).run_packed(&packed, MatMut::row_major(&mut c, m, n).unwrap()).unwrap()
        });
        println!("{name:<36} {:>9.2} {:>9.1}", med * 1e3, 2.0 * (m * k * n) as f64 / med / 1e9);
    }
}

/// The direct stride-1 convolution (forward; the input gradient runs the same kernel) and the
/// direct weight gradient on the 3×3 layers of the ResNet18 /4 U-Net at 128², batch 32, and of
/// the DPT head of V2-Small at 518×686.
fn convs() {
    use depthkit_kernels::conv::direct::conv2d_s1;
    use depthkit_kernels::conv::weight_grad::conv2d_s1_weight_grad;
    use depthkit_kernels::conv::{winograd, ConvGeometry};
    println!("\ndirect 3×3 convolutions ({}): forward and weight gradient", cpu::isa().name());
    println!(
        "{:<36} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9}",
        "shape", "fwd ms", "GFLOP/s", "dW ms", "GFLOP/s", "wino ms", "GFLOP/s"
    );
    for (name, b, c_in, c_out, h, w) in [
        ("unet s5 16→16 @128² b32", 32, 16, 16, 128, 128),
        ("unet s4 128→32 @64² b32", 32, 128, 32, 64, 64),
        ("unet s3 192→64 @32² b32", 32, 192, 64, 32, 32),
        ("unet s3 64→64 @32² b32", 32, 64, 64, 32, 32),
        ("unet s2 384→128 @16² b32", 32, 384, 128, 16, 16),
        ("unet s1 768→256 @8² b32", 32, 768, 256, 8, 8),
        ("unet s1 256→256 @8² b32", 32, 256, 256, 8, 8),
        ("resnet l1 64→64 @32² b32", 32, 64, 64, 32, 32),
        ("r50 dec s2 768→256 @64² b2", 2, 768, 256, 64, 64),
        ("  its dx 256→768 @64² b2", 2, 256, 768, 64, 64),
        ("r50 dec s2 256→256 @64² b2", 2, 256, 256, 64, 64),
        ("r50 dec s3 320→128 @128² b2", 2, 320, 128, 128, 128),
        ("  its dx 128→320 @128² b2", 2, 128, 320, 128, 128),
        ("r50 dec s4 128→64 @256² b2", 2, 128, 64, 256, 256),
        ("r50 dec s4 64→64 @256² b2", 2, 64, 64, 256, 256),
        ("dpt fusion 64→64 @148×196", 1, 64, 64, 148, 196),
        ("dpt head 32→32 @518×686", 1, 32, 32, 518, 686),
        ("dpt head 64→32 @296×392", 1, 64, 32, 296, 392),
        ("dpt fusion 64→64 @74×98", 1, 64, 64, 74, 98),
        ("dpt neck 48→64 @148×196", 1, 48, 64, 148, 196),
        ("1×1 dpt projection 64→64 @296×392", 1, 64, 64, 296, 392),
        ("1×1 dpt reassemble 384→192 @37×49", 1, 384, 192, 37, 49),
        ("1×1 r50 bottleneck 256→64 @64² b8", 8, 256, 64, 64, 64),
    ] {
        let kk = if name.starts_with("1×1") { 1 } else { 3 };
        let g = ConvGeometry::new((b, c_in, h, w), (c_out, c_in, kk, kk), 1, kk / 2).unwrap();
        let x: Vec<f32> = (0..b * c_in * h * w).map(|i| ((i % 97) as f32 - 48.0) / 97.0).collect();
        let wt: Vec<f32> =
            (0..c_out * c_in * kk * kk).map(|i| ((i % 89) as f32 - 44.0) / 89.0).collect();
        let gy: Vec<f32> =
            (0..b * c_out * h * w).map(|i| ((i % 83) as f32 - 41.0) / 83.0).collect();
        let flops = 2.0 * (b * h * w * c_out * c_in * kk * kk) as f64;
        let fwd = median_seconds(5, || {
            std::hint::black_box(conv2d_s1(&g, &x, &wt).unwrap());
        });
        let dw = median_seconds(5, || {
            std::hint::black_box(conv2d_s1_weight_grad(&g, &x, &gy).unwrap());
        });
        // Winograd F(4×4, 3×3) forward where it runs (GFLOP/s of the direct sum's FLOPs).
        let wino = (kk == 3 && winograd::available()).then(|| {
            median_seconds(5, || {
                let epi = depthkit_kernels::Epilogue::NONE;
                std::hint::black_box(winograd::conv3x3_winograd(&g, &x, &wt, &epi).unwrap());
            })
        });
        let wino = wino.map_or(format!("{:>9} {:>9}", "–", "–"), |t| {
            format!("{:>9.2} {:>9.1}", t * 1e3, flops / t / 1e9)
        });
        println!(
            "{name:<36} {:>9.2} {:>9.1} {:>9.2} {:>9.1} {wino}",
            fwd * 1e3,
            flops / fwd / 1e9,
            dw * 1e3,
            flops / dw / 1e9
        );
        if kk == 1 && b == 1 {
            // The same 1×1 convolution as a plain product W · X (X: c_in × h·w).
            let mut y = vec![0f32; c_out * h * w];
            let (wm, xm) = (
                MatRef::row_major(&wt, c_out, c_in).unwrap(),
                MatRef::row_major(&x, c_in, h * w).unwrap(),
            );
            let t = median_seconds(5, || {
                let ym = MatMut::row_major(&mut y, c_out, h * w).unwrap();
                Gemm::new(wm).run(&xm, ym).unwrap()
            });
            let name = "  same as W·X (gemm)";
            println!("{name:<36} {:>9.2} {:>9.1}", t * 1e3, flops / t / 1e9);
        }
    }
}
