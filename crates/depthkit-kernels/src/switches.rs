//! Every `DEPTHKIT_*` environment switch, read once, here, into one typed [`Switches`].
//!
//! The switches exist for measurements, comparisons and tests (every kernel family on one
//! machine); the defaults are what users run. [`ALL`] lists them with their meaning (the same
//! table is in `docs/configuration.md`); [`problems`] names variables that are set but not
//! understood, so that a typo does not silently measure the default.

use std::sync::OnceLock;

/// The prefix every switch shares.
pub const PREFIX: &str = "DEPTHKIT_";

/// One switch: its variable, the values it takes, and what it does.
#[derive(Debug, Clone, Copy)]
pub struct Switch {
    /// The environment variable.
    pub name: &'static str,
    /// The values it understands.
    pub values: &'static str,
    /// What it does.
    pub meaning: &'static str,
}

/// Every switch depthkit reads.
pub const ALL: &[Switch] = &[
    Switch {
        name: "DEPTHKIT_ISA",
        values: "avx2 | portable",
        meaning:
            "caps the kernel family below what the CPU supports (AVX-512 > AVX2+FMA > portable)",
    },
    Switch {
        name: "DEPTHKIT_BF16_ENGINE",
        values: "avx512bf16",
        meaning: "bf16 products on AVX512-BF16 dot products even where the CPU has AMX",
    },
    Switch {
        name: "DEPTHKIT_GEMM_BLOCKING",
        values: "KC,MC,NC[,fixed]",
        meaning: "replaces the GEMM blocking derived from the CPU's caches (0 keeps a value)",
    },
    Switch {
        name: "DEPTHKIT_PROFILE",
        values: "1 | 0",
        meaning: "times each op section; `depthkit bench` prints the table",
    },
    Switch {
        name: "DEPTHKIT_MATMUL",
        values: "candle",
        meaning: "matrix products through candle's matmul instead of depthkit's kernels",
    },
    Switch {
        name: "DEPTHKIT_CONV",
        values: "candle",
        meaning: "convolutions through candle's conv2d instead of depthkit's kernels",
    },
    Switch {
        name: "DEPTHKIT_BATCHNORM",
        values: "candle",
        meaning: "training-mode BatchNorm from candle's elementwise ops instead of the fused op",
    },
    Switch {
        name: "DEPTHKIT_CONV_WGRAD",
        values: "auto | im2col | direct",
        meaning: "how stride-1 weight gradients are computed (auto: the faster on this CPU)",
    },
    Switch {
        name: "DEPTHKIT_CONV_WINOGRAD",
        values: "1 | 0",
        meaning: "0 keeps 3x3 stride-1 convolutions off the Winograd kernel",
    },
    Switch {
        name: "DEPTHKIT_FFMPEG",
        values: "a path | none",
        meaning: "the ffmpeg program for video formats the built-in reader lacks (default: PATH)",
    },
    Switch {
        name: "DEPTHKIT_VIZ_OUT",
        values: "a folder",
        meaning: "tests only: `tests/viz.rs` writes its example figures there for a visual check",
    },
];

/// A kernel-family cap (`DEPTHKIT_ISA`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum IsaCap {
    /// At most AVX2 + FMA.
    Avx2,
    /// The portable kernels only.
    Portable,
}

/// How stride-1 weight gradients are computed (`DEPTHKIT_CONV_WGRAD`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ConvWgrad {
    /// The direct kernel where it is the faster one.
    #[default]
    Auto,
    /// Always `g · colᵀ`.
    Im2col,
    /// The direct kernel wherever it applies.
    Direct,
}

/// The switches in force, as read from the environment.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Switches {
    /// `DEPTHKIT_ISA`.
    pub isa_cap: Option<IsaCap>,
    /// `DEPTHKIT_BF16_ENGINE=avx512bf16`.
    pub bf16_dot_products: bool,
    /// `DEPTHKIT_GEMM_BLOCKING`, as given (the GEMM parses it against its derived blocking).
    pub gemm_blocking: Option<String>,
    /// `DEPTHKIT_PROFILE`.
    pub profile: bool,
    /// `DEPTHKIT_MATMUL=candle`.
    pub candle_matmul: bool,
    /// `DEPTHKIT_CONV=candle`.
    pub candle_conv: bool,
    /// `DEPTHKIT_BATCHNORM=candle`.
    pub candle_batchnorm: bool,
    /// `DEPTHKIT_CONV_WGRAD`.
    pub conv_wgrad: ConvWgrad,
    /// `DEPTHKIT_CONV_WINOGRAD` (true unless `0`).
    pub winograd: bool,
    /// Variables with a value that is not understood: `(name, value)`; they act as unset.
    pub invalid: Vec<(String, String)>,
    /// `DEPTHKIT_*` variables that are not switches.
    pub unknown: Vec<String>,
}

impl Switches {
    /// Reads the switches from `vars` (name, value pairs; other names are ignored).
    pub fn from_vars<I, K, V>(vars: I) -> Switches
    where
        I: IntoIterator<Item = (K, V)>,
        K: AsRef<str>,
        V: AsRef<str>,
    {
        let mut s = Switches { winograd: true, ..Switches::default() };
        for (name, value) in vars {
            let (name, value) = (name.as_ref(), value.as_ref());
            if !name.starts_with(PREFIX) {
                continue;
            }
            let v = value.trim().to_ascii_lowercase();
            let ok = match name {
                "DEPTHKIT_ISA" => match v.as_str() {
                    "avx2" => set(&mut s.isa_cap, Some(IsaCap::Avx2)),
                    "portable" => set(&mut s.isa_cap, Some(IsaCap::Portable)),
                    "" => true,
                    _ => false,
                },
                "DEPTHKIT_BF16_ENGINE" => flag(&mut s.bf16_dot_products, &v, "avx512bf16"),
                "DEPTHKIT_GEMM_BLOCKING" => set(&mut s.gemm_blocking, Some(value.to_string())),
                "DEPTHKIT_PROFILE" => set(&mut s.profile, !v.is_empty() && v != "0"),
                "DEPTHKIT_MATMUL" => flag(&mut s.candle_matmul, &v, "candle"),
                "DEPTHKIT_CONV" => flag(&mut s.candle_conv, &v, "candle"),
                "DEPTHKIT_BATCHNORM" => flag(&mut s.candle_batchnorm, &v, "candle"),
                "DEPTHKIT_CONV_WGRAD" => match v.as_str() {
                    "im2col" => set(&mut s.conv_wgrad, ConvWgrad::Im2col),
                    "direct" => set(&mut s.conv_wgrad, ConvWgrad::Direct),
                    "auto" | "" => true,
                    _ => false,
                },
                "DEPTHKIT_CONV_WINOGRAD" => match v.as_str() {
                    "0" => set(&mut s.winograd, false),
                    "1" | "" => true,
                    _ => false,
                },
                "DEPTHKIT_VIZ_OUT" | "DEPTHKIT_FFMPEG" => true,
                _ => {
                    s.unknown.push(name.to_string());
                    true
                }
            };
            if !ok {
                s.invalid.push((name.to_string(), value.to_string()));
            }
        }
        s.unknown.sort();
        s.invalid.sort();
        s
    }
}

fn set<T>(slot: &mut T, value: T) -> bool {
    *slot = value;
    true
}

/// A switch with one accepted value (and empty for unset).
fn flag(slot: &mut bool, v: &str, accepted: &str) -> bool {
    *slot = v == accepted;
    v.is_empty() || v == accepted
}

/// The switches of this process, read from its environment on first use.
pub fn switches() -> &'static Switches {
    static SWITCHES: OnceLock<Switches> = OnceLock::new();
    SWITCHES.get_or_init(|| {
        Switches::from_vars(
            std::env::vars_os()
                .filter_map(|(k, v)| Some((k.into_string().ok()?, v.into_string().ok()?))),
        )
    })
}

/// One line per `DEPTHKIT_*` variable that is set but not understood (an unknown name, or a
/// value the switch does not take); empty when all is well.
pub fn problems() -> Vec<String> {
    let s = switches();
    let mut out: Vec<String> = s
        .unknown
        .iter()
        .map(|n| format!("{n} is not a depthkit switch (ignored); known: {}", names()))
        .collect();
    for (name, value) in &s.invalid {
        let values = ALL.iter().find(|w| w.name == name).map_or("", |w| w.values);
        out.push(format!("{name}={value:?} is not understood (ignored); it takes {values}"));
    }
    out
}

fn names() -> String {
    ALL.iter().map(|s| s.name).collect::<Vec<_>>().join(", ")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_values_and_mistakes() {
        let none: [(&str, &str); 0] = [];
        let d = Switches::from_vars(none);
        assert!(d.winograd && d.isa_cap.is_none() && !d.profile && d.conv_wgrad == ConvWgrad::Auto);
        let s = Switches::from_vars([
            ("DEPTHKIT_ISA", "AVX2"),
            ("DEPTHKIT_PROFILE", "1"),
            ("DEPTHKIT_CONV_WINOGRAD", "0"),
            ("DEPTHKIT_CONV_WGRAD", "direct"),
            ("DEPTHKIT_MATMUL", "candel"),
            ("DEPTHKIT_ISAA", "portable"),
            ("PATH", "/bin"),
        ]);
        assert_eq!(s.isa_cap, Some(IsaCap::Avx2));
        assert!(s.profile && !s.winograd && !s.candle_matmul);
        assert_eq!(s.conv_wgrad, ConvWgrad::Direct);
        assert_eq!(s.invalid, [("DEPTHKIT_MATMUL".to_string(), "candel".to_string())]);
        assert_eq!(s.unknown, ["DEPTHKIT_ISAA"]);
    }

    #[test]
    fn the_docs_table_lists_every_switch() {
        let doc = concat!(env!("CARGO_MANIFEST_DIR"), "/../../docs/configuration.md");
        let text = std::fs::read_to_string(doc).unwrap();
        for s in ALL {
            assert!(text.contains(&format!("| `{}` |", s.name)), "{} missing from {doc}", s.name);
        }
    }

    #[test]
    fn every_switch_is_listed_once() {
        let mut names: Vec<&str> = ALL.iter().map(|s| s.name).collect();
        names.sort();
        names.dedup();
        assert_eq!(names.len(), ALL.len());
        assert!(names.iter().all(|n| n.starts_with(PREFIX)));
    }
}
