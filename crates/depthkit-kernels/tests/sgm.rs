//! The semi-global matching kernels against straightforward loops, for every ISA this CPU
//! runs, on odd sizes: every vector path must give the portable path's results exactly.

use depthkit_kernels::cpu::{self, Isa};
use depthkit_kernels::sgm::{self, OUT_OF_VIEW};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn isas() -> Vec<Isa> {
    [Isa::Avx512, Isa::Avx2Fma, Isa::Portable].into_iter().filter(|&i| cpu::supported(i)).collect()
}

/// The census signature of one pixel, straight from the definition: neighbours in
/// row-major order, eight to a byte (bit j of a byte is its j-th neighbour), the first byte
/// the most significant; coordinates clamped to the image.
fn census_at(img: &[u8], w: usize, h: usize, x: usize, y: usize) -> u64 {
    let at = |x: isize, y: isize| {
        let x = x.clamp(0, w as isize - 1) as usize;
        let y = y.clamp(0, h as isize - 1) as usize;
        img[y * w + x]
    };
    let c = img[y * w + x];
    let mut bits = Vec::new();
    for dy in -3isize..=3 {
        for dx in -4isize..=4 {
            if (dx, dy) != (0, 0) {
                bits.push(at(x as isize + dx, y as isize + dy) < c);
            }
        }
    }
    assert_eq!(bits.len(), 62);
    bits.chunks(8).fold(0u64, |sig, group| {
        let byte = group.iter().enumerate().fold(0u64, |b, (j, &on)| b | (u64::from(on) << j));
        (sig << 8) | byte
    })
}

#[test]
fn census_matches_the_definition() {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    for (w, h) in [(1, 1), (3, 5), (17, 9), (33, 7), (65, 13), (100, 3)] {
        // Few grey levels, so that ties (not darker) are common.
        let img: Vec<u8> = (0..w * h).map(|_| rng.random_range(0..6u8) * 40).collect();
        let want: Vec<u64> = (0..w * h).map(|i| census_at(&img, w, h, i % w, i / w)).collect();
        for isa in isas() {
            let mut got = vec![0u64; w * h];
            sgm::census_with(isa, &img, w, h, &mut got);
            assert!(got == want, "{isa:?} {w}×{h}");
        }
    }
}

#[test]
fn costs_are_hamming_distances() {
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    for (w, h, nd) in [(1, 1, 16), (5, 2, 16), (37, 3, 32), (50, 4, 48), (19, 2, 64)] {
        let mask = (1u64 << 62) - 1;
        let l: Vec<u64> = (0..w * h).map(|_| rng.random::<u64>() & mask).collect();
        let r: Vec<u64> = (0..w * h).map(|_| rng.random::<u64>() & mask).collect();
        let mut want = vec![0u8; w * h * nd];
        for y in 0..h {
            for x in 0..w {
                for d in 0..nd {
                    want[(y * w + x) * nd + d] = if x < d {
                        OUT_OF_VIEW
                    } else {
                        (l[y * w + x] ^ r[y * w + x - d]).count_ones() as u8
                    };
                }
            }
        }
        for isa in isas() {
            let mut got = vec![0u8; w * h * nd];
            sgm::census_costs_with(isa, &l, &r, w, h, nd, &mut got);
            assert!(got == want, "{isa:?} {w}×{h}×{nd}");
        }
    }
}

/// One path direction's costs from the recurrence, pixel by pixel: `r = (rx, ry)` is the
/// step along the path (`p − r` is the previous pixel).
fn path_costs(
    c: &[u8],
    w: usize,
    h: usize,
    nd: usize,
    (rx, ry): (isize, isize),
    p1: u32,
    p2: u32,
) -> Vec<u32> {
    let mut l = vec![0u32; w * h * nd];
    // Rows in the order the path runs (top-down when it goes down), columns likewise.
    let ys: Vec<usize> = if ry < 0 { (0..h).rev().collect() } else { (0..h).collect() };
    let xs: Vec<usize> = if rx < 0 { (0..w).rev().collect() } else { (0..w).collect() };
    for &y in &ys {
        for &x in &xs {
            let (px, py) = (x as isize - rx, y as isize - ry);
            let p = (y * w + x) * nd;
            if px < 0 || py < 0 || px >= w as isize || py >= h as isize {
                for d in 0..nd {
                    l[p + d] = u32::from(c[p + d]);
                }
                continue;
            }
            let q = (py as usize * w + px as usize) * nd;
            let prev: Vec<u32> = l[q..q + nd].to_vec();
            let m = *prev.iter().min().unwrap();
            for d in 0..nd {
                let mut best = prev[d].min(m + p2);
                if d > 0 {
                    best = best.min(prev[d - 1] + p1);
                }
                if d + 1 < nd {
                    best = best.min(prev[d + 1] + p1);
                }
                l[p + d] = u32::from(c[p + d]) + best - m;
            }
        }
    }
    l
}

/// Costs from the definition (see `costs_are_hamming_distances`).
fn reference_costs(l: &[u64], r: &[u64], w: usize, h: usize, nd: usize) -> Vec<u8> {
    let mut c = vec![0u8; w * h * nd];
    for y in 0..h {
        for x in 0..w {
            for d in 0..nd {
                c[(y * w + x) * nd + d] = if x < d {
                    OUT_OF_VIEW
                } else {
                    (l[y * w + x] ^ r[y * w + x - d]).count_ones() as u8
                };
            }
        }
    }
    c
}

/// Random census signatures for a pair; `similar` makes the right one a shifted copy with
/// noise, so that costs have clear minima, as in real images.
fn signatures(rng: &mut ChaCha8Rng, w: usize, h: usize) -> (Vec<u64>, Vec<u64>) {
    let mask = (1u64 << 62) - 1;
    let l: Vec<u64> = (0..w * h).map(|_| rng.random::<u64>() & mask).collect();
    let r: Vec<u64> = (0..w * h)
        .map(|i| {
            if rng.random_bool(0.7) {
                l[(i + 3) % (w * h)] ^ (1 << rng.random_range(0..62))
            } else {
                rng.random::<u64>() & mask
            }
        })
        .collect();
    (l, r)
}

const DOWN: [(isize, isize); 4] = [(1, 0), (0, 1), (1, 1), (-1, 1)];
const UP: [(isize, isize); 4] = [(-1, 0), (0, -1), (-1, -1), (1, -1)];

fn path_sum(
    c: &[u8],
    w: usize,
    h: usize,
    nd: usize,
    dirs: &[(isize, isize)],
    p1: u32,
    p2: u32,
) -> Vec<u16> {
    let all: Vec<Vec<u32>> = dirs.iter().map(|&r| path_costs(c, w, h, nd, r, p1, p2)).collect();
    (0..w * h * nd).map(|i| all.iter().map(|l| l[i]).sum::<u32>() as u16).collect()
}

const AGGREGATION_CASES: [(usize, usize, usize, u32, u32); 5] = [
    (1, 1, 16, 3, 20),
    (7, 5, 16, 7, 100),
    (13, 9, 48, 10, 40),
    (31, 4, 32, 1, 2048),
    (5, 17, 64, 0, 0),
];

#[test]
fn aggregation_matches_the_recurrence() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    for (w, h, nd, p1, p2) in AGGREGATION_CASES {
        let (l, r) = signatures(&mut rng, w, h);
        let c = reference_costs(&l, &r, w, h, nd);
        let (want_down, want_up) =
            (path_sum(&c, w, h, nd, &DOWN, p1, p2), path_sum(&c, w, h, nd, &UP, p1, p2));
        for isa in isas() {
            let (mut down, mut up) = (vec![0u16; c.len()], vec![0u16; c.len()]);
            sgm::aggregate_with(isa, &l, &r, w, h, nd, (p1 as u16, p2 as u16), &mut down, &mut up);
            assert!(down == want_down, "{isa:?} {w}×{h}×{nd}: top-down pass");
            assert!(up == want_up, "{isa:?} {w}×{h}×{nd}: bottom-up pass");
        }
    }
}

/// Winner-take-all from the definition over `s(x, y, d)`: (left disparities, right ones).
fn reference_winners(
    s: impl Fn(usize, usize, usize) -> u16,
    w: usize,
    h: usize,
    nd: usize,
    uniq: u8,
) -> (Vec<f32>, Vec<u16>) {
    let (mut want_l, mut want_r) = (vec![0f32; w * h], vec![0u16; w * h]);
    for y in 0..h {
        for x in 0..w {
            let costs: Vec<u16> = (0..nd).map(|d| s(x, y, d)).collect();
            let m = *costs.iter().min().unwrap();
            let d = costs.iter().position(|&v| v == m).unwrap();
            let rival = (0..nd).any(|k| {
                k.abs_diff(d) > 1
                    && u32::from(costs[k]) * (100 - u32::from(uniq)) < u32::from(m) * 100
            });
            want_l[y * w + x] = if uniq > 0 && rival {
                f32::INFINITY
            } else if d == 0 || d == nd - 1 {
                d as f32
            } else {
                let (p, c, n) = (costs[d - 1] as i32, costs[d] as i32, costs[d + 1] as i32);
                d as f32 + (p - n) as f32 / (2 * (p + n - 2 * c).max(1)) as f32
            };
            // Right view: the least S(x + d, d), the smallest d on ties.
            let mut best = (u16::MAX, 0u16);
            for d in 0..nd.min(w - x) {
                if s(x + d, y, d) < best.0 {
                    best = (s(x + d, y, d), d as u16);
                }
            }
            want_r[y * w + x] = best.1;
        }
    }
    (want_l, want_r)
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|f| f.to_bits()).collect()
}

#[test]
fn single_pass_is_five_paths_and_their_winners() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    for ((w, h, nd, p1, p2), uniq) in AGGREGATION_CASES.into_iter().zip([0, 10, 0, 5, 0]) {
        let (l, r) = signatures(&mut rng, w, h);
        let c = reference_costs(&l, &r, w, h, nd);
        let five = path_sum(&c, w, h, nd, &[DOWN[0], DOWN[1], DOWN[2], DOWN[3], UP[0]], p1, p2);
        let (want_l, want_r) =
            reference_winners(|x, y, d| five[(y * w + x) * nd + d], w, h, nd, uniq);
        for isa in isas() {
            let (mut dl, mut dr) = (vec![0f32; w * h], vec![0u16; w * h]);
            sgm::single_pass_with(
                isa,
                &l,
                &r,
                w,
                h,
                nd,
                (p1 as u16, p2 as u16),
                uniq,
                &mut dl,
                &mut dr,
            );
            assert!(bits(&dl) == bits(&want_l), "{isa:?} {w}×{h}×{nd}: left disparities");
            assert!(dr == want_r, "{isa:?} {w}×{h}×{nd}: right disparities");
        }
    }
}

#[test]
fn winners_match_the_definition() {
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    for (w, h, nd, uniq) in
        [(1, 1, 16, 0), (9, 3, 16, 10), (23, 4, 32, 0), (40, 2, 48, 15), (17, 5, 64, 5)]
    {
        // Coarse values: ties at the minimum are common.
        let a: Vec<u16> = (0..w * h * nd).map(|_| rng.random_range(0..40u16) * 50).collect();
        let b: Vec<u16> = (0..w * h * nd).map(|_| rng.random_range(0..40u16) * 50).collect();
        let s = |x: usize, y: usize, d: usize| a[(y * w + x) * nd + d] + b[(y * w + x) * nd + d];
        let (want_l, want_r) = reference_winners(s, w, h, nd, uniq);
        for isa in isas() {
            let (mut l, mut r) = (vec![0f32; w * h], vec![0u16; w * h]);
            sgm::winners_with(isa, &a, &b, w, h, nd, uniq, &mut l, &mut r);
            assert!(bits(&l) == bits(&want_l), "{isa:?} {w}×{h}×{nd}: left disparities");
            assert!(r == want_r, "{isa:?} {w}×{h}×{nd}: right disparities");
        }
    }
}

#[test]
#[should_panic(expected = "multiple of 16")]
fn odd_disparity_counts_are_refused() {
    let s = vec![0u64; 4];
    let (mut a, mut b) = (vec![0u16; 80], vec![0u16; 80]);
    sgm::aggregate(&s, &s, 4, 1, 20, (1, 2), &mut a, &mut b);
}
