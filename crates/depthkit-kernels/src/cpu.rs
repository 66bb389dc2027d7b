//! Run-time selection of the SIMD family.

use std::sync::OnceLock;

/// The micro-kernel family a process uses, detected once.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Isa {
    /// AVX-512F (x86-64).
    Avx512,
    /// AVX2 with FMA (x86-64).
    Avx2Fma,
    /// Portable Rust, any target.
    Portable,
}

impl Isa {
    /// A short name for logs and benchmark tables.
    pub fn name(self) -> &'static str {
        match self {
            Isa::Avx512 => "avx512f",
            Isa::Avx2Fma => "avx2+fma",
            Isa::Portable => "portable",
        }
    }
}

/// The best family this CPU supports. `DEPTHKIT_ISA=avx2|portable` (read once) caps it, for
/// comparisons and for testing every path on one machine.
pub fn isa() -> Isa {
    static ISA: OnceLock<Isa> = OnceLock::new();
    *ISA.get_or_init(|| {
        let cap = std::env::var("DEPTHKIT_ISA").unwrap_or_default().to_ascii_lowercase();
        let detected = detect();
        match cap.as_str() {
            "portable" => Isa::Portable,
            "avx2" if detected != Isa::Portable => Isa::Avx2Fma,
            _ => detected,
        }
    })
}

#[cfg(target_arch = "x86_64")]
fn detect() -> Isa {
    if std::arch::is_x86_feature_detected!("avx512f") {
        Isa::Avx512
    } else if std::arch::is_x86_feature_detected!("avx2")
        && std::arch::is_x86_feature_detected!("fma")
    {
        Isa::Avx2Fma
    } else {
        Isa::Portable
    }
}

#[cfg(not(target_arch = "x86_64"))]
fn detect() -> Isa {
    Isa::Portable
}

/// The family that runs for a requested one on this CPU: `isa` itself if the CPU has it, else
/// the next one down (AVX-512 → AVX2 + FMA → portable).
pub fn available(isa: Isa) -> Isa {
    match isa {
        Isa::Avx512 if supported(Isa::Avx512) => Isa::Avx512,
        Isa::Avx512 | Isa::Avx2Fma if supported(Isa::Avx2Fma) => Isa::Avx2Fma,
        _ => Isa::Portable,
    }
}

/// Whether `isa` can run on this CPU (every family can be forced in tests).
pub fn supported(isa: Isa) -> bool {
    match isa {
        Isa::Portable => true,
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => std::arch::is_x86_feature_detected!("avx512f"),
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2Fma => {
            std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
        }
        #[cfg(not(target_arch = "x86_64"))]
        _ => false,
    }
}

/// Whether this CPU runs 512-bit vector instructions as two 256-bit halves (AMD Zen 4,
/// CPUID family 19h with AVX-512): there AVX-512 brings no extra throughput, and a kernel's
/// AVX2 form can be the faster one (its loads and shuffles are cheaper). Read once.
pub fn splits_512() -> bool {
    static SPLITS: OnceLock<bool> = OnceLock::new();
    *SPLITS.get_or_init(detect_split)
}

#[cfg(target_arch = "x86_64")]
fn detect_split() -> bool {
    use std::arch::x86_64::__cpuid;
    if !supported(Isa::Avx512) {
        return false;
    }
    // Leaf 0: the vendor string in EBX, EDX, ECX; leaf 1: the family in EAX (base family in
    // bits 8..12, extended family added in bits 20..28 when the base is 0xF).
    let v = __cpuid(0);
    let vendor = [v.ebx, v.edx, v.ecx].map(u32::to_le_bytes).concat();
    let eax = __cpuid(1).eax;
    let base = (eax >> 8) & 0xF;
    let family = if base == 0xF { base + ((eax >> 20) & 0xFF) } else { base };
    vendor == b"AuthenticAMD" && family == 0x19
}

#[cfg(not(target_arch = "x86_64"))]
fn detect_split() -> bool {
    false
}
