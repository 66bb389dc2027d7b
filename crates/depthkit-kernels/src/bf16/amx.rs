//! The AMX engine: CPU and OS support, the tile configuration, and the 32 × 32 micro-tile on
//! `tdpbf16ps`. The instructions are written with `asm!` (Rust has no stable AMX intrinsics);
//! the CPU features are read with `cpuid`, the OS support from XCR0, and the tile state is
//! requested from Linux once per process.

use std::arch::asm;
use std::sync::OnceLock;

/// Whether the CPU has AMX-BF16 and AMX-TILE, the OS saves the tile state, and Linux granted
/// this process the tile data (asked once).
pub(super) fn available() -> bool {
    static OK: OnceLock<bool> = OnceLock::new();
    *OK.get_or_init(|| {
        let (max, l7) = (std::arch::x86_64::__cpuid(0).eax, std::arch::x86_64::__cpuid_count(7, 0));
        let amx = max >= 7 && (l7.edx >> 22) & 1 == 1 && (l7.edx >> 24) & 1 == 1;
        // OSXSAVE (cpuid 1, ecx bit 27), then XCR0 bits 17–18 (tile config and data).
        let os = amx && (std::arch::x86_64::__cpuid(1).ecx >> 27) & 1 == 1 && {
            let (lo, _hi): (u32, u32);
            // SAFETY: OSXSAVE is set, so xgetbv(0) is defined.
            unsafe {
                asm!("xgetbv", in("ecx") 0, out("eax") lo, out("edx") _hi, options(nomem, nostack))
            };
            (lo >> 17) & 3 == 3
        };
        // ARCH_REQ_XCOMP_PERM (0x1023) for XFEATURE_XTILEDATA (18).
        // SAFETY: a plain syscall with integer arguments.
        os && unsafe { libc::syscall(libc::SYS_arch_prctl, 0x1023, 18) } == 0
    })
}

/// The tile configuration: eight 16-row × 64-byte tiles.
#[repr(C, align(64))]
struct TileConfig {
    palette: u8,
    start_row: u8,
    reserved: [u8; 14],
    colsb: [u16; 16],
    rows: [u8; 16],
}

static CONFIG: TileConfig = TileConfig {
    palette: 1,
    start_row: 0,
    reserved: [0; 14],
    colsb: [64, 64, 64, 64, 64, 64, 64, 64, 0, 0, 0, 0, 0, 0, 0, 0],
    rows: [16, 16, 16, 16, 16, 16, 16, 16, 0, 0, 0, 0, 0, 0, 0, 0],
};

/// Loads the tile configuration on this thread and releases it when dropped.
pub(super) struct Tiles;

impl Tiles {
    /// # Safety
    /// Only where [`available`] is true (CPU, OS and permission checked).
    pub(super) unsafe fn configure() -> Tiles {
        // SAFETY: AMX is available (the caller's contract); CONFIG is a valid palette-1
        // configuration, 64-byte aligned.
        unsafe { asm!("ldtilecfg [{}]", in(reg) &CONFIG as *const TileConfig, options(nostack)) };
        Tiles
    }
}

impl Drop for Tiles {
    fn drop(&mut self) {
        // SAFETY: releases the tile state this thread configured.
        unsafe { asm!("tilerelease", options(nostack)) };
    }
}

/// One 32 × 32 micro-tile: `c (+)= Ã · B̃` over `kb` blocks of 32.
///
/// # Safety
/// Tiles configured on this thread; `a` holds `kb · 32 · 32` bf16 (panel layout), `b` the
/// same (VNNI panel layout); `c` a 32 × 32 f32 tile with row stride `ldc` elements.
pub(super) unsafe fn micro(
    kb: usize,
    a: *const u16,
    b: *const u16,
    c: *mut f32,
    ldc: usize,
    accumulate: bool,
) {
    let cs = ldc * 4;
    // SAFETY (whole body): every tile access stays inside the buffers described above.
    unsafe {
        if accumulate {
            asm!(
                "tileloadd tmm0, [{c} + {s}*1]",
                "tileloadd tmm1, [{c1} + {s}*1]",
                "tileloadd tmm2, [{c2} + {s}*1]",
                "tileloadd tmm3, [{c3} + {s}*1]",
                c = in(reg) c, c1 = in(reg) c.add(16), c2 = in(reg) c.add(16 * ldc),
                c3 = in(reg) c.add(16 * ldc + 16), s = in(reg) cs, options(nostack)
            );
        } else {
            asm!(
                "tilezero tmm0",
                "tilezero tmm1",
                "tilezero tmm2",
                "tilezero tmm3",
                options(nostack)
            );
        }
        for i in 0..kb {
            let ap = a.add(i * 1024);
            let bp = b.add(i * 1024);
            asm!(
                "tileloadd tmm4, [{a} + {s64}*1]",
                "tileloadd tmm5, [{a1} + {s64}*1]",
                "tileloadd tmm6, [{b} + {s128}*1]",
                "tileloadd tmm7, [{b1} + {s128}*1]",
                "tdpbf16ps tmm0, tmm4, tmm6",
                "tdpbf16ps tmm1, tmm4, tmm7",
                "tdpbf16ps tmm2, tmm5, tmm6",
                "tdpbf16ps tmm3, tmm5, tmm7",
                a = in(reg) ap, a1 = in(reg) ap.add(512), b = in(reg) bp, b1 = in(reg) bp.add(32),
                s64 = in(reg) 64usize, s128 = in(reg) 128usize, options(nostack)
            );
        }
        asm!(
            "tilestored [{c} + {s}*1], tmm0",
            "tilestored [{c1} + {s}*1], tmm1",
            "tilestored [{c2} + {s}*1], tmm2",
            "tilestored [{c3} + {s}*1], tmm3",
            c = in(reg) c, c1 = in(reg) c.add(16), c2 = in(reg) c.add(16 * ldc),
            c3 = in(reg) c.add(16 * ldc + 16), s = in(reg) cs, options(nostack)
        );
    }
}
