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
        use crate::switches::{switches, IsaCap};
        let detected = detect();
        match switches().isa_cap {
            Some(IsaCap::Portable) => Isa::Portable,
            Some(IsaCap::Avx2) if detected != Isa::Portable => Isa::Avx2Fma,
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

/// The data caches one core sees, in bytes, as the CPU reports them (read once).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Caches {
    /// Level-1 data cache per core.
    pub l1d: usize,
    /// Its associativity (ways), for the analytical blocking model.
    pub l1d_ways: usize,
    /// Level-2 cache per core.
    pub l2: usize,
    /// The last-level cache's share per core: its size divided by the logical CPUs that the
    /// CPU says share it (CPUID counts the whole die or CCX, not only the CPUs this process
    /// sees, so a virtual machine's share is not inflated by its neighbours being invisible).
    pub l3_per_core: usize,
    /// Where the numbers came from: `"cpuid"`, `"sysfs"` or `"default"`.
    pub source: &'static str,
}

impl Caches {
    /// Caches of the given sizes (KiB for L1d and L2, MiB for the L3 share), for the blocking
    /// models' tests.
    #[cfg(test)]
    pub(crate) fn of(l1d_kib: usize, ways: usize, l2_kib: usize, l3_mib: usize) -> Caches {
        Caches {
            l1d: l1d_kib << 10,
            l1d_ways: ways,
            l2: l2_kib << 10,
            l3_per_core: l3_mib << 20,
            source: "test",
        }
    }

    /// What is assumed when nothing can be read: 32 KiB 8-way L1d, 512 KiB L2, 2 MiB of L3
    /// per core (the smallest of the x86 server cores of the last decade, so that blocking
    /// derived from it fits everywhere).
    pub const DEFAULT: Caches = Caches {
        l1d: 32 << 10,
        l1d_ways: 8,
        l2: 512 << 10,
        l3_per_core: 2 << 20,
        source: "default",
    };
}

/// This CPU's caches: CPUID (leaf 4 on Intel, 0x8000001D on AMD), then Linux's
/// `/sys/devices/system/cpu/cpu0/cache`, then [`Caches::DEFAULT`]; values that make no sense
/// (a zero, an L2 smaller than the L1d) fall back to the default one by one. Read once.
pub fn caches() -> Caches {
    static CACHES: OnceLock<Caches> = OnceLock::new();
    *CACHES.get_or_init(|| {
        let found = cpuid_caches().or_else(sysfs_caches).unwrap_or(Caches::DEFAULT);
        sanitize(found)
    })
}

fn sanitize(c: Caches) -> Caches {
    let d = Caches::DEFAULT;
    let l1d = if (4 << 10..=1 << 20).contains(&c.l1d) { c.l1d } else { d.l1d };
    let l1d_ways = if (1..=64).contains(&c.l1d_ways) { c.l1d_ways } else { d.l1d_ways };
    let l2 = if c.l2 > l1d && c.l2 <= 64 << 20 { c.l2 } else { d.l2.max(2 * l1d) };
    let l3_per_core = if c.l3_per_core > 0 { c.l3_per_core } else { l2 };
    Caches { l1d, l1d_ways, l2, l3_per_core, source: c.source }
}

/// One cache level as CPUID describes it.
#[derive(Debug, Clone, Copy)]
struct Level {
    level: u32,
    data: bool,
    bytes: usize,
    ways: usize,
    sharing: usize,
}

/// Gathers L1d, L2 and L3 from a list of levels (instruction caches already left out).
fn from_levels(levels: &[Level], source: &'static str) -> Option<Caches> {
    let find = |lv: u32| levels.iter().find(|l| l.level == lv && l.data);
    let l1 = find(1)?;
    let l2 = find(2)?;
    let l3_per_core = find(3).map_or(0, |l| l.bytes / l.sharing.max(1));
    Some(Caches { l1d: l1.bytes, l1d_ways: l1.ways, l2: l2.bytes, l3_per_core, source })
}

#[cfg(target_arch = "x86_64")]
fn cpuid_caches() -> Option<Caches> {
    use std::arch::x86_64::{__cpuid, __cpuid_count};
    let v = __cpuid(0);
    let vendor = [v.ebx, v.edx, v.ecx].map(u32::to_le_bytes).concat();
    // Intel: deterministic cache parameters in leaf 4; AMD (and Hygon): the same layout in
    // leaf 0x8000001D, present when CPUID 0x80000001 ECX bit 22 (TOPOEXT) is set.
    let leaf = match vendor.as_slice() {
        b"GenuineIntel" if v.eax >= 4 => 4,
        b"AuthenticAMD" | b"HygonGenuine" => {
            let max_ext = __cpuid(0x8000_0000).eax;
            let topoext = max_ext >= 0x8000_0001 && __cpuid(0x8000_0001).ecx & (1 << 22) != 0;
            if !topoext || max_ext < 0x8000_001D {
                return None;
            }
            0x8000_001D
        }
        _ => return None,
    };
    let mut levels = Vec::new();
    for sub in 0..16 {
        let r = __cpuid_count(leaf, sub);
        let kind = r.eax & 0x1F; // 0: no more caches, 1: data, 2: instruction, 3: unified
        if kind == 0 {
            break;
        }
        let line = (r.ebx & 0xFFF) as usize + 1;
        let partitions = ((r.ebx >> 12) & 0x3FF) as usize + 1;
        let ways = (r.ebx >> 22) as usize + 1;
        let sets = r.ecx as usize + 1;
        levels.push(Level {
            level: (r.eax >> 5) & 0x7,
            data: kind != 2,
            bytes: line * partitions * ways * sets,
            ways,
            sharing: ((r.eax >> 14) & 0xFFF) as usize + 1,
        });
    }
    from_levels(&levels, "cpuid")
}

#[cfg(not(target_arch = "x86_64"))]
fn cpuid_caches() -> Option<Caches> {
    None
}

/// Linux's description of cpu0's caches (`index*/level`, `type`, `size`, `ways_of_associativity`,
/// `shared_cpu_list`).
fn sysfs_caches() -> Option<Caches> {
    let base = std::path::Path::new("/sys/devices/system/cpu/cpu0/cache");
    let mut levels = Vec::new();
    for entry in std::fs::read_dir(base).ok()?.flatten() {
        let dir = entry.path();
        let read = |name: &str| std::fs::read_to_string(dir.join(name)).ok();
        let (Some(level), Some(kind), Some(size)) = (read("level"), read("type"), read("size"))
        else {
            continue;
        };
        let size = size.trim();
        let (digits, unit) =
            size.split_at(size.find(|c: char| !c.is_ascii_digit()).unwrap_or(size.len()));
        let scale = match unit {
            "K" => 1 << 10,
            "M" => 1 << 20,
            "G" => 1 << 30,
            _ => 1,
        };
        let sharing = read("shared_cpu_list").map_or(1, |s| cpu_list_len(s.trim()));
        levels.push(Level {
            level: level.trim().parse().ok()?,
            data: kind.trim() != "Instruction",
            bytes: digits.parse::<usize>().ok()? * scale,
            ways: read("ways_of_associativity").and_then(|w| w.trim().parse().ok()).unwrap_or(8),
            sharing,
        });
    }
    from_levels(&levels, "sysfs")
}

/// The number of CPUs in a Linux CPU list such as `0-3,8-11`.
fn cpu_list_len(list: &str) -> usize {
    list.split(',')
        .filter_map(|part| match part.split_once('-') {
            Some((a, b)) => Some(b.parse::<usize>().ok()?.checked_sub(a.parse().ok()?)? + 1),
            None => part.parse::<usize>().ok().map(|_| 1),
        })
        .sum::<usize>()
        .max(1)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cpu_lists_are_counted() {
        assert_eq!(cpu_list_len("0"), 1);
        assert_eq!(cpu_list_len("0-1"), 2);
        assert_eq!(cpu_list_len("0-3,8-11"), 8);
        assert_eq!(cpu_list_len(""), 1);
    }

    #[test]
    fn caches_are_sane() {
        let c = caches();
        assert!(c.l1d >= 4 << 10 && c.l2 > c.l1d && c.l3_per_core > 0, "{c:?}");
        let bad = Caches { l1d: 0, l1d_ways: 0, l2: 0, l3_per_core: 0, source: "test" };
        let fixed = sanitize(bad);
        assert_eq!((fixed.l1d, fixed.l1d_ways, fixed.l2), (32 << 10, 8, 512 << 10));
    }
}
