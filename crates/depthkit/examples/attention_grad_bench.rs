//! Times the attention backward on one layer of a ViT: forward with gradients, then the
//! backward of `sum(out · g)` into the fused q/k/v projection, medians of `AB_RUNS` runs.
//!
//! ```text
//! AB_T=1370 AB_B=2 AB_HEADS=6 AB_D=384 cargo run --release --example attention_grad_bench
//! ```
use std::time::Instant;

use candle::{Device, Tensor, Var};
use depthkit::ops::{attention_qkv, Precision};

fn env(name: &str, default: usize) -> usize {
    std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

/// This process's user + system CPU time in seconds (from `/proc`, Linux only; 0 elsewhere):
/// on a shared machine it moves far less than the wall clock.
fn cpu_seconds() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    let after = stat.rsplit(')').next().unwrap_or("");
    let f: Vec<&str> = after.split_whitespace().collect();
    // Fields 14 and 15 of the file, the 12th and 13th after the command name, in ticks.
    let tick = |i: usize| f.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    (tick(11) + tick(12)) / 100.0
}

fn main() -> candle::Result<()> {
    let (t, b, heads, d) =
        (env("AB_T", 1370), env("AB_B", 2), env("AB_HEADS", 6), env("AB_D", 384));
    let runs = env("AB_RUNS", 7);
    let dev = Device::Cpu;
    let x = Var::from_tensor(&Tensor::randn(0f32, 1.0, (b, t, 3 * d), &dev)?)?;
    let g = Tensor::randn(0f32, 1.0, (b, t, d), &dev)?;
    let scale = 1.0 / ((d / heads) as f64).sqrt();
    let (mut fwd, mut bwd) = (Vec::new(), Vec::new());
    let (mut cpu_f, mut cpu_b) = (0.0, 0.0);
    for i in 0..runs + 1 {
        let c0 = cpu_seconds();
        let t0 = Instant::now();
        let o = attention_qkv(x.as_tensor(), heads, scale, Precision::F32)?;
        let loss = (o * &g)?.sum_all()?;
        let t1 = Instant::now();
        let c1 = cpu_seconds();
        let grads = loss.backward()?;
        let gx = grads.get(x.as_tensor()).expect("gradient");
        let _ = gx.sum_all()?.to_scalar::<f32>()?;
        let t2 = Instant::now();
        if i > 0 {
            cpu_f += c1 - c0;
            cpu_b += cpu_seconds() - c1;
        }
        fwd.push((t1 - t0).as_secs_f64() * 1e3);
        bwd.push((t2 - t1).as_secs_f64() * 1e3);
    }
    let med = |v: &mut Vec<f64>| {
        v.remove(0);
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let hd = d / heads;
    let flop = |n: f64| n * 2.0 * (b * heads) as f64 * (t * t * hd) as f64 / 1e9;
    let (f, bk) = (med(&mut fwd), med(&mut bwd));
    let (cf, cb) = (cpu_f / runs as f64 * 1e3, cpu_b / runs as f64 * 1e3);
    println!(
        "T {t} B {b} heads {heads} d {d}: forward {f:.1} ms ({:.0} GFLOP/s; CPU {cf:.0} ms), \
         backward {bk:.1} ms ({:.0} GFLOP/s of 5 products; CPU {cb:.0} ms)",
        flop(2.0) / f * 1e3,
        flop(5.0) / bk * 1e3
    );
    Ok(())
}
