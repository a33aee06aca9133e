//! The CPU this runs on, from `/proc/cpuinfo`: its model name, the flags that matter for the
//! speed and the int8 kernels of ONNX Runtime (AVX2, AVX-512, VNNI, AMX), and the int8 format
//! the set-up chooses for it. The rule is `deploy/convert/cpu_int8.py`'s (the set-up runs it
//! before any Rust is built); a test checks that both agree on recorded `/proc/cpuinfo` heads.

use std::collections::BTreeSet;
use std::path::Path;

use serde::Serialize;

/// Flags that make a VNNI dot product (32-bit sums of u8×s8 pairs).
pub const VNNI: [&str; 3] = ["avx512_vnni", "avx_vnni", "amx_int8"];
/// The flags shown, in this order.
pub const SHOWN: [&str; 5] = ["avx2", "avx512f", "avx512_vnni", "avx_vnni", "amx_int8"];

#[derive(Debug, thiserror::Error)]
pub enum CpuError {
    #[error("{path}: {detail}")]
    Read { path: String, detail: String },
}

/// One CPU's model and flags.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct CpuInfo {
    pub model: String,
    /// Every flag of the first processor.
    #[serde(skip)]
    pub flags: BTreeSet<String>,
}

/// The int8 format the set-up quantises in for a CPU, and why.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Int8Choice {
    /// `U8S8`, `U8S8-reduce-range` or `U8U8` (the names of the set-up's records).
    pub format: &'static str,
    pub reason: String,
}

impl CpuInfo {
    /// Parses a `/proc/cpuinfo` text (the first processor's `model name` and `flags`); `source`
    /// names it in the error.
    pub fn parse(source: &str, text: &str) -> Result<CpuInfo, CpuError> {
        let mut model = None;
        let mut flags = None;
        for line in text.lines() {
            let Some((key, value)) = line.split_once(':') else { continue };
            match key.trim() {
                "model name" if model.is_none() => model = Some(value.trim().to_string()),
                "flags" if flags.is_none() => flags = Some(value.split_whitespace().map(str::to_string).collect()),
                _ => {}
            }
        }
        let flags = flags.ok_or_else(|| CpuError::Read {
            path: source.into(),
            detail: "no 'flags' line (not a /proc/cpuinfo?)".into(),
        })?;
        Ok(CpuInfo {
            model: model.unwrap_or_else(|| "unknown".into()),
            flags,
        })
    }

    /// The CPU of this machine (`/proc/cpuinfo`).
    pub fn this_machine() -> Result<CpuInfo, CpuError> {
        Self::read(Path::new("/proc/cpuinfo"))
    }

    pub fn read(path: &Path) -> Result<CpuInfo, CpuError> {
        let text = std::fs::read_to_string(path).map_err(|e| CpuError::Read {
            path: path.display().to_string(),
            detail: e.to_string(),
        })?;
        Self::parse(&path.display().to_string(), &text)
    }

    pub fn has(&self, flag: &str) -> bool {
        self.flags.contains(flag)
    }

    /// The flags of [`SHOWN`] this CPU has, in that order.
    pub fn shown_flags(&self) -> Vec<&'static str> {
        SHOWN.iter().copied().filter(|f| self.has(f)).collect()
    }

    /// `avx2,avx512f,…`, or `none` (the set-up's records write the same).
    pub fn flags_line(&self) -> String {
        let f = self.shown_flags();
        if f.is_empty() {
            "none".into()
        } else {
            f.join(",")
        }
    }

    /// The set-up's rule (deploy/convert/cpu_int8.py): VNNI → U8S8; AVX2 without VNNI →
    /// U8S8-reduce-range (7-bit weights keep the int16 pair sums from saturating); no AVX2 → U8U8.
    pub fn int8_format(&self) -> Int8Choice {
        let vnni: Vec<&str> = VNNI.iter().copied().filter(|f| self.has(f)).collect();
        if !vnni.is_empty() {
            return Int8Choice {
                format: "U8S8",
                reason: format!("VNNI ({}): U8S8 sums pairs in 32 bits", vnni.join(", ")),
            };
        }
        if self.has("avx2") {
            return Int8Choice {
                format: "U8S8-reduce-range",
                reason: "AVX2 without VNNI: 7-bit weights keep U8S8's int16 pair sums from saturating".into(),
            };
        }
        Int8Choice {
            format: "U8U8",
            reason: "no AVX2: U8U8 never saturates".into(),
        }
    }
}

/// What a report says of the CPU it ran on (`farsight bench`'s header and JSON).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CpuSummary {
    pub model: String,
    /// Of [`SHOWN`], the flags it has.
    pub flags: Vec<&'static str>,
    pub int8_format: &'static str,
    /// Cores this process may use.
    pub cores: usize,
    /// `/proc/loadavg` (1, 5, 15 minutes) when the summary was taken.
    pub load_average: Option<[f64; 3]>,
}

impl CpuSummary {
    /// This machine now; `None` where /proc/cpuinfo cannot be read.
    pub fn now() -> Option<CpuSummary> {
        let c = CpuInfo::this_machine().ok()?;
        Some(CpuSummary {
            model: c.model.clone(),
            flags: c.shown_flags(),
            int8_format: c.int8_format().format,
            cores: std::thread::available_parallelism().map_or(1, |n| n.get()),
            load_average: load_average(),
        })
    }
}

impl std::fmt::Display for CpuSummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let flags = if self.flags.is_empty() {
            "none".to_string()
        } else {
            self.flags.join(",")
        };
        write!(f, "{} ({flags}; int8 {}), {} cores", self.model, self.int8_format, self.cores)?;
        if let Some([a, b, c]) = self.load_average {
            write!(f, ", load {a:.2} {b:.2} {c:.2}")?;
        }
        Ok(())
    }
}

/// `/proc/loadavg`'s three averages.
pub fn load_average() -> Option<[f64; 3]> {
    let text = std::fs::read_to_string("/proc/loadavg").ok()?;
    let mut it = text.split_whitespace().map(|v| v.parse::<f64>().ok());
    Some([it.next()??, it.next()??, it.next()??])
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fixture(name: &str) -> CpuInfo {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/cpuinfo").join(name);
        CpuInfo::read(&path).unwrap()
    }

    #[test]
    fn recorded_cpus_get_their_model_flags_and_format() {
        let amd = fixture("amd-epyc-avx2.txt");
        assert_eq!(amd.model, "AMD EPYC");
        assert_eq!(amd.shown_flags(), vec!["avx2"]);
        assert_eq!(amd.int8_format().format, "U8S8-reduce-range");
        let intel = fixture("intel-xeon-6975p-vnni.txt");
        assert_eq!(intel.model, "Intel(R) Xeon(R) 6975P-C");
        assert_eq!(intel.shown_flags(), vec!["avx2", "avx512f", "avx512_vnni", "avx_vnni", "amx_int8"]);
        assert_eq!(intel.int8_format().format, "U8S8");
        let old = fixture("intel-xeon-e5-2670-no-avx2.txt");
        assert_eq!(old.model, "Intel(R) Xeon(R) CPU E5-2670 0 @ 2.60GHz");
        assert!(old.shown_flags().is_empty());
        assert_eq!(old.flags_line(), "none");
        assert_eq!(old.int8_format().format, "U8U8");
    }

    #[test]
    fn a_text_without_flags_is_refused_by_name() {
        let e = CpuInfo::parse("x.txt", "processor : 0\nmodel name : X\n").unwrap_err().to_string();
        assert_eq!(e, "x.txt: no 'flags' line (not a /proc/cpuinfo?)");
        // Only the first processor counts.
        let two = CpuInfo::parse("t", "flags : avx2\nmodel name : A\nflags : avx512_vnni\nmodel name : B\n").unwrap();
        assert_eq!((two.model.as_str(), two.int8_format().format), ("A", "U8S8-reduce-range"));
    }
}
