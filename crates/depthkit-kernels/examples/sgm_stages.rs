//! Times the SGM stages on a random texture pair: `cargo run --release -p depthkit-kernels
//! --example sgm_stages [W H ND RUNS]`.

use std::time::Instant;

use depthkit_kernels::sgm;

fn main() {
    let a: Vec<usize> = std::env::args().skip(1).filter_map(|s| s.parse().ok()).collect();
    let (w, h, nd, runs) = (
        *a.first().unwrap_or(&741),
        *a.get(1).unwrap_or(&500),
        *a.get(2).unwrap_or(&80),
        *a.get(3).unwrap_or(&5),
    );
    let mut seed = 1u64;
    let mut next = || {
        seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (seed >> 56) as u8
    };
    let left: Vec<u8> = (0..w * h).map(|_| next()).collect();
    let right: Vec<u8> = (0..w * h).map(|i| left[(i + 7).min(w * h - 1)]).collect();
    let (mut cl, mut cr) = (vec![0u64; w * h], vec![0u64; w * h]);
    let (mut down, mut up) = (vec![0u16; w * h * nd], vec![0u16; w * h * nd]);
    let (mut disp, mut rd) = (vec![0f32; w * h], vec![0u16; w * h]);
    for _ in 0..runs {
        let t0 = Instant::now();
        sgm::census(&left, w, h, &mut cl);
        sgm::census(&right, w, h, &mut cr);
        let t1 = Instant::now();
        sgm::single_pass(&cl, &cr, w, h, nd, (7, 100), 0, &mut disp, &mut rd);
        let t2 = Instant::now();
        sgm::aggregate(&cl, &cr, w, h, nd, (7, 100), &mut down, &mut up);
        let t3 = Instant::now();
        sgm::winners(&down, &up, w, h, nd, 0, &mut disp, &mut rd);
        let t4 = Instant::now();
        let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3;
        println!(
            "census {:.1} single pass (5 paths) {:.1} | 8 paths: aggregate {:.1} winners {:.1} total {:.1} ms ({})",
            ms(t0, t1),
            ms(t1, t2),
            ms(t2, t3),
            ms(t3, t4),
            ms(t0, t4),
            sgm::path_name(depthkit_kernels::cpu::isa())
        );
    }
}
