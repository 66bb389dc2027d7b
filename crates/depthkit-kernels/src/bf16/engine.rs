//! Which bf16 engine this process has, and whether it may run the other.

use std::sync::OnceLock;

/// How the bf16 products are computed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Engine {
    /// AMX tiles (`tdpbf16ps`).
    Amx,
    /// AVX512-BF16 dot products (`vdpbf16ps`) on the same packed panels.
    Avx512Bf16,
}

impl Engine {
    /// A short name for reports: `amx` or `avx512bf16`.
    pub fn name(self) -> &'static str {
        match self {
            Engine::Amx => "amx",
            Engine::Avx512Bf16 => "avx512bf16",
        }
    }
}

/// Whether this CPU and OS can run `engine`.
pub fn supported(engine: Engine) -> bool {
    #[cfg(all(target_arch = "x86_64", target_os = "linux"))]
    {
        match engine {
            Engine::Amx => super::amx::available(),
            Engine::Avx512Bf16 => super::avx512::available(),
        }
    }
    #[cfg(not(all(target_arch = "x86_64", target_os = "linux")))]
    {
        let _ = engine;
        false
    }
}

/// The bf16 engine of this process: AMX where the CPU and OS offer it (unless
/// `DEPTHKIT_BF16_ENGINE=avx512bf16` asks for the other), else AVX512-BF16, else none.
pub fn engine() -> Option<Engine> {
    static ENGINE: OnceLock<Option<Engine>> = OnceLock::new();
    *ENGINE.get_or_init(|| {
        let forced = crate::switches::switches().bf16_dot_products;
        if supported(Engine::Amx) && !forced {
            Some(Engine::Amx)
        } else if supported(Engine::Avx512Bf16) {
            Some(Engine::Avx512Bf16)
        } else {
            None
        }
    })
}

/// Whether this process can multiply in bf16 at all ([`engine`] is not `None`).
pub fn available() -> bool {
    engine().is_some()
}
