//! GFLOP/s of each micro-kernel family on the shapes depthkit's models run, against the
//! machine's measured FMA peak. `cargo bench -p depthkit-kernels --bench gemm [FAMILY...]`
//! (families: bf16, avx512, avx2, portable; all by default). Set RAYON_NUM_THREADS to compare
//! thread counts.

use std::time::Instant;

use depthkit_kernels::cpu::{self, Isa};
use depthkit_kernels::peak::fma_peak_gflops;
use depthkit_kernels::{Gemm, MatMut, MatRef};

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

/// Median seconds of `reps` calls (after one warm-up) of `product(A, B, C)` on one shape.
fn time_shape(
    (m, k, n, bt): (usize, usize, usize, bool),
    reps: usize,
    product: impl Fn(MatRef<'_>, MatRef<'_>, MatMut<'_>),
) -> f64 {
    let a: Vec<f32> = (0..m * k).map(|i| ((i % 97) as f32 - 48.0) / 97.0).collect();
    let b: Vec<f32> = (0..k * n).map(|i| ((i % 89) as f32 - 44.0) / 89.0).collect();
    let mut c = vec![0f32; m * n];
    let am = MatRef::row_major(&a, m, k).unwrap();
    let bm = if bt {
        MatRef::row_major(&b, n, k).unwrap().t()
    } else {
        MatRef::row_major(&b, k, n).unwrap()
    };
    median_seconds(reps, || product(am, bm, MatMut::row_major(&mut c, m, n).unwrap()))
}

/// One warm-up call, then the median of `reps` timed calls, in seconds.
fn median_seconds(reps: usize, mut run: impl FnMut()) -> f64 {
    run();
    let mut times: Vec<f64> = (0..reps)
        .map(|_| {
            let t = Instant::now();
            run();
            t.elapsed().as_secs_f64()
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
    let (shapes, only): (Vec<String>, Vec<String>) =
        args.into_iter().partition(|a| a.starts_with("shape="));
    let shape_wanted =
        |name: &str| shapes.is_empty() || shapes.iter().any(|s| name.contains(&s[6..]));
    let wanted = |name: &str| only.is_empty() || only.iter().any(|o| name.starts_with(o.as_str()));
    let threads = rayon::current_num_threads();
    println!("threads: {threads}; detected: {}", cpu::isa().name());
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
        println!("{:<36} {:>9} {:>9}", "shape", "ms", "GFLOP/s");
        let model = MODEL.iter().map(|&(name, m, k, n, bt, _)| (name, m, k, n, bt));
        for (name, m, k, n, bt) in model.chain(SHAPES.iter().copied()) {
            if !shape_wanted(name) {
                continue;
            }
            let med = time_shape((m, k, n, bt), 7, |a, b, c| {
                Gemm::new(a).engine(engine).run(&b, c).unwrap()
            });
            println!("{name:<36} {:>9.2} {:>9.1}", med * 1e3, 2.0 * (m * k * n) as f64 / med / 1e9);
        }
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
        let peak = fma_peak_gflops(isa, 400);
        let bl = depthkit_kernels::gemm::blocking(isa);
        println!(
            "\n{} (FMA peak {peak:.0} GFLOP/s; {}×{} tile, KC {} MC {} NC {})",
            isa.name(),
            bl.mr,
            bl.nr,
            bl.kc,
            bl.mc,
            bl.nc
        );
        println!(
            "{:<36} {:>9} {:>9} {:>7}",
            "V2-Small 518×686 (B packed per call)", "ms", "GFLOP/s", "% peak"
        );
        let (mut total_s, mut total_flops) = (0.0, 0.0);
        let mut family = [(0.0, 0.0); 2];
        for (i, &(name, m, k, n, bt, times)) in MODEL.iter().enumerate() {
            let reps = if isa == Isa::Portable { 2 } else { 7 };
            let med = time_shape((m, k, n, bt), reps, |a, b, c| {
                Gemm::new(a).isa(isa).run(&b, c).unwrap()
            });
            let flops = 2.0 * (m * k * n) as f64;
            let gf = flops / med / 1e9;
            println!("{name:<36} {:>9.2} {gf:>9.1} {:>6.0}%", med * 1e3, 100.0 * gf / peak);
            total_s += med * times as f64;
            total_flops += flops * times as f64;
            let f = &mut family[usize::from(i >= 4)];
            f.0 += med * times as f64;
            f.1 += flops * times as f64;
        }
        for (what, (t, f)) in [
            ("linears per forward", family[0]),
            ("attention per forward", family[1]),
            ("all per forward", (total_s, total_flops)),
        ] {
            let gf = f / t / 1e9;
            println!("{what:<36} {:>9.1} {gf:>9.1} {:>6.0}%", t * 1e3, 100.0 * gf / peak);
        }
        println!("{:<36} {:>9} {:>9} {:>7}", "other shapes", "ms", "GFLOP/s", "% peak");
        for &(name, m, k, n, bt) in SHAPES {
            let reps = if isa == Isa::Portable { 2 } else { 7 };
            let med = time_shape((m, k, n, bt), reps, |a, b, c| {
                Gemm::new(a).isa(isa).run(&b, c).unwrap()
            });
            let gf = 2.0 * (m * k * n) as f64 / med / 1e9;
            println!("{name:<36} {:>9.2} {gf:>9.1} {:>6.0}%", med * 1e3, 100.0 * gf / peak);
        }
    }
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
    use depthkit_kernels::conv::{conv2d_s1, Conv2dS1};
    use depthkit_kernels::conv_grad::conv2d_s1_weight_grad;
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
    ] {
        let kk = if name.starts_with("1×1") { 1 } else { 3 };
        let g = Conv2dS1 { b, c_in, h, w, c_out, kh: kk, kw: kk, pad: kk / 2 };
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
        let wino = (kk == 3 && depthkit_kernels::winograd::available()).then(|| {
            median_seconds(5, || {
                let epi = depthkit_kernels::Epilogue::NONE;
                std::hint::black_box(
                    depthkit_kernels::winograd::conv3x3_winograd(&g, &x, &wt, &epi).unwrap(),
                );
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
