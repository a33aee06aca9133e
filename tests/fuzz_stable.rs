//! The fuzz targets of `fuzz/` on the stable toolchain: random mutation of seed inputs (bit and
//! byte flips, interesting values, inserts, deletes, splices, truncation) with every execution
//! under `catch_unwind`. No coverage guidance — that is what `cargo +nightly fuzz` adds; this
//! harness needs no nightly and runs in the normal build.
//!
//! * `fuzz_smoke` (default `cargo test`): seeds plus a few hundred mutations per target.
//! * `fuzz_bounded` (ignored; `bash fuzz/run.sh` runs it): each target for
//!   `FARSIGHT_FUZZ_SECONDS` (default 30) seconds; crashing inputs go to
//!   `target/fuzz-stable/<target>/`.
//! * `write_seed_corpus` (ignored): writes the seeds to `$FARSIGHT_FUZZ_CORPUS/<target>/` for
//!   cargo-fuzz.

#[path = "../fuzz/targets.rs"]
mod targets;

use std::sync::Mutex;
use std::time::{Duration, Instant};

struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }
    fn below(&mut self, n: usize) -> usize {
        if n == 0 {
            0
        } else {
            (self.next() % n as u64) as usize
        }
    }
}

const INTERESTING: [&[u8]; 12] = [
    &[0],
    &[0xFF],
    &[0x7F],
    &[0x80],
    &[0xFF, 0xFF],
    &[0, 0],
    &[0xFF, 0xFF, 0xFF, 0xFF],
    &[0, 0, 0, 0],
    &[0x7F, 0xFF, 0xFF, 0xFF],
    &[0, 0, 0x80, 0x7F], // +inf (f32 LE)
    &[0, 0, 0xC0, 0x7F], // NaN (f32 LE)
    &[0x10, 0x27, 0, 0], // 10000
];

fn mutate(rng: &mut Rng, input: &[u8], pool: &[Vec<u8>]) -> Vec<u8> {
    let mut v = input.to_vec();
    for _ in 0..1 + rng.below(4) {
        match rng.below(9) {
            0 if !v.is_empty() => {
                let i = rng.below(v.len());
                v[i] ^= 1 << rng.below(8);
            }
            1 if !v.is_empty() => {
                let i = rng.below(v.len());
                v[i] = rng.next() as u8;
            }
            2 if !v.is_empty() => {
                let val = INTERESTING[rng.below(INTERESTING.len())];
                let i = rng.below(v.len());
                for (k, b) in val.iter().enumerate() {
                    if let Some(x) = v.get_mut(i + k) {
                        *x = *b;
                    }
                }
            }
            3 => {
                let i = rng.below(v.len() + 1);
                let n = 1 + rng.below(16);
                let bytes: Vec<u8> = (0..n).map(|_| rng.next() as u8).collect();
                v.splice(i..i, bytes);
            }
            4 if !v.is_empty() => {
                let i = rng.below(v.len());
                let n = 1 + rng.below((v.len() - i).min(64));
                v.drain(i..i + n);
            }
            5 if !v.is_empty() => {
                v.truncate(rng.below(v.len()));
            }
            6 if !pool.is_empty() => {
                // Splice: our head, another input's tail.
                let other = &pool[rng.below(pool.len())];
                let cut = rng.below(v.len() + 1);
                let from = rng.below(other.len() + 1);
                v.truncate(cut);
                v.extend_from_slice(&other[from..]);
            }
            7 if v.len() > 1 => {
                // Duplicate a chunk (repeated chunks and markers).
                let i = rng.below(v.len());
                let n = 1 + rng.below((v.len() - i).min(128));
                let chunk = v[i..i + n].to_vec();
                let at = rng.below(v.len() + 1);
                v.splice(at..at, chunk);
            }
            8 if v.len() >= 4 => {
                // Add or subtract a small number from a 32-bit big-endian field (PNG sizes, lengths).
                let i = rng.below(v.len() - 3);
                let x = u32::from_be_bytes([v[i], v[i + 1], v[i + 2], v[i + 3]]);
                let d = (rng.below(64) as u32).wrapping_sub(32);
                v[i..i + 4].copy_from_slice(&x.wrapping_add(d).to_be_bytes());
            }
            _ => v.push(rng.next() as u8),
        }
    }
    v.truncate(1 << 20);
    v
}

static PANIC_MESSAGE: Mutex<String> = Mutex::new(String::new());

#[derive(Debug, Default)]
struct Stats {
    execs: u64,
    crashes: u64,
    first_crash: Option<String>,
}

/// Runs `target` over its seeds, then on mutations until `budget` elapsed or `max_execs` ran.
fn fuzz(target: &str, budget: Duration, max_execs: u64, seed: u64) -> Stats {
    let seeds = targets::seeds(target);
    let mut pool = seeds.clone();
    let mut rng = Rng(seed | 1);
    let mut stats = Stats::default();
    let out = std::path::Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join("../fuzz-stable")
        .join(target);
    let start = Instant::now();
    let prev = std::panic::take_hook();
    std::panic::set_hook(Box::new(|info| {
        *PANIC_MESSAGE.lock().unwrap_or_else(|p| p.into_inner()) = info.to_string();
    }));
    let mut i = 0usize;
    while stats.execs < max_execs && (stats.execs < seeds.len() as u64 || start.elapsed() < budget) {
        let input = if i < seeds.len() {
            seeds[i].clone()
        } else {
            let base = &pool[rng.below(pool.len())];
            mutate(&mut rng, base, &pool)
        };
        i += 1;
        stats.execs += 1;
        if std::panic::catch_unwind(|| targets::run(target, &input)).is_err() {
            stats.crashes += 1;
            let msg = PANIC_MESSAGE.lock().unwrap_or_else(|p| p.into_inner()).clone();
            if stats.first_crash.is_none() {
                stats.first_crash = Some(msg);
            }
            let _ = std::fs::create_dir_all(&out);
            let _ = std::fs::write(out.join(format!("crash-{}", stats.crashes)), &input);
        } else if rng.below(8) == 0 {
            // Keep some mutants so that mutations stack up over generations.
            if pool.len() < 512 {
                pool.push(input);
            } else {
                let k = seeds.len() + rng.below(pool.len() - seeds.len());
                pool[k] = input;
            }
        }
    }
    std::panic::set_hook(prev);
    stats
}

#[test]
fn fuzz_smoke() {
    for (k, t) in targets::TARGETS.iter().enumerate() {
        let s = fuzz(t, Duration::from_secs(3), 400, 0x5EED + k as u64);
        eprintln!("fuzz smoke {t}: {} executions, {} crashes", s.execs, s.crashes);
        assert_eq!(s.crashes, 0, "{t}: {:?}", s.first_crash);
    }
}

#[test]
#[ignore = "bounded fuzzing run; bash fuzz/run.sh"]
fn fuzz_bounded() {
    let secs: u64 = std::env::var("FARSIGHT_FUZZ_SECONDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(30);
    let only = std::env::var("FARSIGHT_FUZZ_TARGET").unwrap_or_default();
    let seed = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(1, |d| d.as_nanos() as u64);
    let mut failed = Vec::new();
    for t in targets::TARGETS.iter().filter(|t| only.is_empty() || only == **t) {
        let s = fuzz(t, Duration::from_secs(secs), u64::MAX, seed);
        println!("FUZZ-STABLE {t}: {} executions in {secs} s, {} crashes", s.execs, s.crashes);
        if let Some(m) = &s.first_crash {
            println!("  first crash: {m}");
            failed.push(*t);
        }
    }
    assert!(failed.is_empty(), "crashes in {failed:?} (inputs in target/fuzz-stable/)");
}

#[test]
#[ignore = "writes the seed corpus for cargo-fuzz; bash fuzz/run.sh"]
fn write_seed_corpus() {
    let Some(dir) = std::env::var_os("FARSIGHT_FUZZ_CORPUS") else {
        panic!("set FARSIGHT_FUZZ_CORPUS");
    };
    for t in targets::TARGETS {
        let d = std::path::Path::new(&dir).join(t);
        std::fs::create_dir_all(&d).unwrap();
        for (i, s) in targets::seeds(t).iter().enumerate() {
            std::fs::write(d.join(format!("seed-{i}")), s).unwrap();
        }
    }
}
