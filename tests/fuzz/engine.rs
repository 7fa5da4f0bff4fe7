//! A small coverage-free fuzzing engine: inputs are valid seeds (documented examples, files made
//! by the project's writers and simulator) mutated byte- and token-wise, or raw random bytes;
//! every input runs under `catch_unwind`, a wall-clock bound and a per-input allocation bound.
//!
//! Deterministic: input `i` of target `t` is a function of (`LIDAR_INS_FUZZ_SEED`, `t`, `i`)
//! only, so `LIDAR_INS_FUZZ_FIRST=i LIDAR_INS_FUZZ_INPUTS=1` replays one input.

use rand::{Rng, RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Inputs per target in the test command (`LIDAR_INS_FUZZ_INPUTS` overrides).
pub const DEFAULT_INPUTS: u64 = 100_000;
pub const DEFAULT_SEED: u64 = 0x11DA_5EED_2026;
/// An input slower than this is a hang (the typical input takes microseconds).
pub const HANG_LIMIT: Duration = Duration::from_secs(2);
/// A stuck input aborts the process after this, printing how to replay it.
const WATCHDOG: Duration = Duration::from_secs(60);
/// No single allocation may be larger: the allocator refuses it (the process then aborts with
/// the input printed), so an allocation driven by a length field cannot take the machine down.
const HARD_ALLOC_LIMIT: usize = 1 << 30;

// ---- allocation accounting, per thread (tests of this binary run in parallel) ----

thread_local! {
    static LIVE: Cell<isize> = const { Cell::new(0) };
    static PEAK: Cell<isize> = const { Cell::new(0) };
    static LARGEST: Cell<usize> = const { Cell::new(0) };
    static CURRENT: Cell<(u64, u64)> = const { Cell::new((0, u64::MAX)) };
    static IN_HOOK: Cell<bool> = const { Cell::new(false) };
    static REACHED: Cell<bool> = const { Cell::new(false) };
}

/// Called by a target when an input got through its decoder (decoded, applied, extracted
/// lines): the report counts them, showing that inputs get past the first checks.
pub fn reached() {
    REACHED.with(|r| r.set(true));
}

/// The test binary's allocator: the system's, with per-thread live/peak/largest accounting.
pub struct Accounting;

fn account(grow: isize, size: usize) -> bool {
    let _ = LIVE.try_with(|l| {
        let now = l.get() + grow;
        l.set(now);
        let _ = PEAK.try_with(|p| p.set(p.get().max(now)));
    });
    let _ = LARGEST.try_with(|m| m.set(m.get().max(size)));
    if size <= HARD_ALLOC_LIMIT || IN_HOOK.try_with(|h| h.replace(true)).unwrap_or(true) {
        return true;
    }
    let (seed, index) = CURRENT.try_with(|c| c.get()).unwrap_or((0, u64::MAX));
    eprintln!(
        "fuzz: refused an allocation of {size} bytes (limit {HARD_ALLOC_LIMIT}) at input {index}; \
         replay: LIDAR_INS_FUZZ_SEED={seed} LIDAR_INS_FUZZ_FIRST={index} LIDAR_INS_FUZZ_INPUTS=1"
    );
    false
}

unsafe impl GlobalAlloc for Accounting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        if !account(l.size() as isize, l.size()) {
            return std::ptr::null_mut();
        }
        unsafe { System.alloc(l) }
    }
    unsafe fn alloc_zeroed(&self, l: Layout) -> *mut u8 {
        if !account(l.size() as isize, l.size()) {
            return std::ptr::null_mut();
        }
        unsafe { System.alloc_zeroed(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        let _ = LIVE.try_with(|c| c.set(c.get() - l.size() as isize));
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        if !account(n as isize - l.size() as isize, n) {
            return std::ptr::null_mut();
        }
        unsafe { System.realloc(p, l, n) }
    }
}

fn reset_peak() {
    let live = LIVE.with(|l| l.get());
    PEAK.with(|p| p.set(live));
    LARGEST.with(|m| m.set(0));
}

/// Bytes above the live set at the input's start, at the input's worst moment.
fn peak_growth(base: isize) -> usize {
    (PEAK.with(|p| p.get()) - base).max(0) as usize
}

/// Run `f`, returning its result, the growth of this thread's live heap at its worst moment
/// and its largest single allocation (bytes).
pub fn measure<R>(f: impl FnOnce() -> R) -> (R, usize, usize) {
    let base = LIVE.with(|l| l.get());
    reset_peak();
    let r = f();
    (r, peak_growth(base), LARGEST.with(|m| m.get()))
}

// ---- configuration ----

fn env_u64(name: &str) -> Option<u64> {
    let v = std::env::var(name).ok()?;
    let v = v.replace('_', "");
    v.strip_prefix("0x")
        .map(|h| u64::from_str_radix(h, 16))
        .unwrap_or_else(|| v.parse())
        .ok()
}

pub fn inputs() -> u64 {
    env_u64("LIDAR_INS_FUZZ_INPUTS").unwrap_or(DEFAULT_INPUTS)
}

pub fn seed() -> u64 {
    env_u64("LIDAR_INS_FUZZ_SEED").unwrap_or(DEFAULT_SEED)
}

fn first() -> u64 {
    env_u64("LIDAR_INS_FUZZ_FIRST").unwrap_or(0)
}

fn fnv(s: &str) -> u64 {
    s.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| {
        (h ^ b as u64).wrapping_mul(0x0100_0000_01b3)
    })
}

pub fn input_rng(seed: u64, target: &str, i: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed ^ fnv(target) ^ i.wrapping_mul(0x9E37_79B9_7F4A_7C15))
}

// ---- the mutator ----

const INTERESTING_U64: [u64; 12] = [
    0,
    1,
    0x7f,
    0x80,
    0xff,
    0xffff,
    0x7fff_ffff,
    0x8000_0000,
    0xffff_ffff,
    0x1_0000_0000,
    i64::MAX as u64,
    u64::MAX,
];
/// Reals decoders get wrong: signed zeros, NaN, infinities, extremes, subnormals, π.
pub const INTERESTING_F64: [f64; 18] = [
    0.0,
    -0.0,
    1.0,
    -1.0,
    0.5,
    f64::NAN,
    f64::INFINITY,
    f64::NEG_INFINITY,
    f64::MAX,
    f64::MIN,
    f64::MIN_POSITIVE,
    5e-324,
    1e-300,
    1e-12,
    1e12,
    1e300,
    std::f64::consts::PI,
    -std::f64::consts::PI,
];
const TOKENS: [&str; 24] = [
    "NaN",
    "nan",
    "inf",
    "-inf",
    "1e999",
    "-1e999",
    "-0",
    "0",
    "-1",
    "18446744073709551616",
    "99999999999999999999999",
    "4294967295",
    "\n",
    " ",
    "\"",
    ",",
    ":",
    "{",
    "}",
    "[",
    "]",
    "null",
    "true",
    "FLASER 3 ",
];

fn offset(rng: &mut ChaCha8Rng, len: usize) -> usize {
    if len == 0 {
        0
    } else {
        rng.random_range(0..len)
    }
}

fn overwrite(data: &mut [u8], at: usize, bytes: &[u8]) {
    let end = (at + bytes.len()).min(data.len());
    data[at..end].copy_from_slice(&bytes[..end - at]);
}

/// A number-like token of a text input replaced by an interesting one.
fn replace_token(data: &mut Vec<u8>, rng: &mut ChaCha8Rng) {
    let at = offset(rng, data.len());
    let is_num = |b: u8| b.is_ascii_digit() || b == b'.' || b == b'-' || b == b'e';
    let start = (0..=at)
        .rev()
        .find(|&k| !is_num(data[k]))
        .map_or(0, |k| k + 1);
    let end = (at..data.len())
        .find(|&k| !is_num(data[k]))
        .unwrap_or(data.len());
    let token = TOKENS[rng.random_range(0..TOKENS.len())].as_bytes();
    data.splice(start.min(end)..end, token.iter().copied());
}

fn mutate_once(data: &mut Vec<u8>, seeds: &[Vec<u8>], rng: &mut ChaCha8Rng) {
    let len = data.len();
    let at = offset(rng, len);
    match rng.random_range(0..13) {
        0 if len > 0 => data[at] ^= 1 << rng.random_range(0..8),
        1 if len > 0 => data[at] = rng.random(),
        2 if len > 0 => data[at] = [0u8, 1, 0x7f, 0x80, 0xff][rng.random_range(0..5)],
        3 if len > 0 => {
            let v = INTERESTING_U64[rng.random_range(0..INTERESTING_U64.len())];
            let width = [1usize, 2, 4, 8][rng.random_range(0..4)];
            overwrite(data, at, &v.to_le_bytes()[..width]);
        }
        4 if len > 0 => {
            let v = INTERESTING_F64[rng.random_range(0..INTERESTING_F64.len())];
            if rng.random() {
                overwrite(data, at, &v.to_le_bytes());
            } else {
                overwrite(data, at, &(v as f32).to_le_bytes());
            }
        }
        5 => {
            let n = rng.random_range(1..=16);
            let bytes: Vec<u8> = (0..n).map(|_| rng.random()).collect();
            data.splice(at..at, bytes);
        }
        6 if len > 0 => {
            let n = rng.random_range(1..=(len - at).min(64));
            data.drain(at..at + n);
        }
        7 if len > 0 => {
            let n = rng.random_range(1..=(len - at).min(64));
            let chunk = data[at..at + n].to_vec();
            let to = offset(rng, len);
            data.splice(to..to, chunk);
        }
        8 => data.truncate(at),
        9 => {
            let other = &seeds[rng.random_range(0..seeds.len())];
            let from = offset(rng, other.len());
            data.truncate(at);
            data.extend_from_slice(&other[from..]);
        }
        10 if len > 0 => {
            let d: i8 = rng.random_range(-16..=16);
            data[at] = data[at].wrapping_add(d as u8);
        }
        11 if len > 0 => replace_token(data, rng),
        _ => {
            let n = rng.random_range(1..=8);
            let bytes: Vec<u8> = (0..n).map(|_| rng.random()).collect();
            overwrite(data, at, &bytes);
        }
    }
}

/// One input: a mutated seed (1–8 mutations), or now and then raw random bytes.
pub fn make_input(seeds: &[Vec<u8>], rng: &mut ChaCha8Rng, max_len: usize) -> Vec<u8> {
    if seeds.is_empty() || rng.random_ratio(1, 32) {
        let n = rng.random_range(0..=256.min(max_len));
        let mut v = vec![0u8; n];
        rng.fill_bytes(&mut v);
        return v;
    }
    let mut data = seeds[rng.random_range(0..seeds.len())].clone();
    let n = 1 + (rng.next_u32().trailing_zeros() as usize).min(7);
    for _ in 0..n {
        mutate_once(&mut data, seeds, rng);
    }
    data.truncate(max_len);
    data
}

// ---- the run ----

/// What one target's run found.
#[derive(Debug, Clone, Default)]
pub struct Report {
    pub target: String,
    pub seed: u64,
    pub first: u64,
    /// Seeds (unmutated) that get through the decoder: the seeds are valid inputs.
    pub seeds_reaching: usize,
    pub inputs: u64,
    /// Inputs that got through the decoder ([`reached`]).
    pub reached: u64,
    pub panics: u64,
    pub hangs: u64,
    pub over_alloc: u64,
    pub slowest_ms: f64,
    pub peak_growth_mb: f64,
    pub largest_alloc_mb: f64,
    pub peak_rss_mb: f64,
    pub elapsed_s: f64,
    /// Replay lines of the first failing inputs.
    pub failures: Vec<String>,
}

impl Report {
    fn json(&self) -> String {
        format!(
            "{{\"target\":\"{}\",\"seed\":{},\"first\":{},\"seeds_reaching\":{},\"inputs\":{},\"reached\":{},\"panics\":{},\"hangs\":{},\
             \"over_alloc\":{},\"slowest_ms\":{:.3},\"peak_growth_mb\":{:.2},\"largest_alloc_mb\":{:.2},\
             \"peak_rss_mb\":{:.1},\"elapsed_s\":{:.2}}}",
            self.target,
            self.seed,
            self.first,
            self.seeds_reaching,
            self.inputs,
            self.reached,
            self.panics,
            self.hangs,
            self.over_alloc,
            self.slowest_ms,
            self.peak_growth_mb,
            self.largest_alloc_mb,
            self.peak_rss_mb,
            self.elapsed_s
        )
    }
}

/// Peak resident set of the process (`VmHWM`, MB).
pub fn peak_rss_mb() -> f64 {
    let s = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    s.lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<f64>().ok())
        .map_or(0.0, |kb| kb / 1024.0)
}

/// A target: its name, seeds, longest input, and the allocation bound of one input (bytes, as a
/// function of the input's length).
pub struct Target {
    pub name: &'static str,
    pub seeds: Vec<Vec<u8>>,
    pub max_len: usize,
    pub alloc_bound: fn(usize) -> usize,
}

fn save_input(target: &str, seed: u64, i: u64, data: &[u8]) -> String {
    let dir = std::env::temp_dir().join("lidar-ins-fuzz");
    let _ = std::fs::create_dir_all(&dir);
    let path = dir.join(format!("{target}-{seed}-{i}.bin"));
    let _ = std::fs::write(&path, data);
    path.display().to_string()
}

fn watchdog(target: &'static str, seed: u64, progress: Arc<AtomicU64>) -> Arc<AtomicU64> {
    let done = Arc::new(AtomicU64::new(0));
    let d = done.clone();
    std::thread::spawn(move || {
        let mut last = (u64::MAX, Instant::now());
        while d.load(Ordering::Relaxed) == 0 {
            std::thread::sleep(Duration::from_millis(200));
            let now = progress.load(Ordering::Relaxed);
            if now != last.0 {
                last = (now, Instant::now());
            } else if last.1.elapsed() > WATCHDOG {
                eprintln!(
                    "fuzz {target}: input {now} hangs (> {WATCHDOG:?}); replay: \
                     LIDAR_INS_FUZZ_SEED={seed} LIDAR_INS_FUZZ_FIRST={now} LIDAR_INS_FUZZ_INPUTS=1 \
                     cargo test --release --test fuzz {target}"
                );
                std::process::abort();
            }
        }
    });
    done
}

/// Run `check` on the target's inputs; it must not panic, hang or allocate beyond the bound.
/// Returns the report (also printed as one JSON line); the caller asserts on it.
pub fn run(t: &Target, mut check: impl FnMut(&[u8])) -> Report {
    let (seed, first, n) = (seed(), first(), inputs());
    eprintln!(
        "fuzz {}: seed {seed} (LIDAR_INS_FUZZ_SEED), inputs {first}..{} ({} seeds)",
        t.name,
        first + n,
        t.seeds.len()
    );
    let progress = Arc::new(AtomicU64::new(first));
    let done = watchdog(t.name, seed, progress.clone());
    let mut rep = Report {
        target: t.name.into(),
        seed,
        first,
        ..Report::default()
    };
    for s in &t.seeds {
        REACHED.with(|r| r.set(false));
        check(s);
        rep.seeds_reaching += usize::from(REACHED.with(|r| r.get()));
    }
    // `LIDAR_INS_FUZZ_SAVE=1`: every input is written before it runs (for one that aborts)
    let save_each = std::env::var_os("LIDAR_INS_FUZZ_SAVE").is_some();
    let start = Instant::now();
    for i in first..first + n {
        progress.store(i, Ordering::Relaxed);
        let mut rng = input_rng(seed, t.name, i);
        let data = make_input(&t.seeds, &mut rng, t.max_len);
        if save_each {
            eprintln!(
                "fuzz {}: input {i} saved as {}",
                t.name,
                save_input(t.name, seed, i, &data)
            );
        }
        CURRENT.with(|c| c.set((seed, i)));
        let base = LIVE.with(|l| l.get());
        reset_peak();
        REACHED.with(|r| r.set(false));
        let t0 = Instant::now();
        let outcome = catch_unwind(AssertUnwindSafe(|| check(&data)));
        let took = t0.elapsed();
        let growth = peak_growth(base);
        let largest = LARGEST.with(|m| m.get());
        rep.inputs += 1;
        rep.reached += u64::from(REACHED.with(|r| r.get()));
        rep.slowest_ms = rep.slowest_ms.max(took.as_secs_f64() * 1e3);
        rep.peak_growth_mb = rep.peak_growth_mb.max(growth as f64 / 1048576.0);
        rep.largest_alloc_mb = rep.largest_alloc_mb.max(largest as f64 / 1048576.0);
        let failed = [
            (outcome.is_err(), "panic", &mut rep.panics),
            (took > HANG_LIMIT, "hang", &mut rep.hangs),
            (
                growth > (t.alloc_bound)(data.len()),
                "over-allocation",
                &mut rep.over_alloc,
            ),
        ];
        for (bad, what, count) in failed {
            if bad {
                *count += 1;
                if rep.failures.len() < 10 {
                    let file = save_input(t.name, seed, i, &data);
                    rep.failures.push(format!(
                        "{what} at input {i} ({took:?}, {growth} bytes; saved {file}); replay: \
                         LIDAR_INS_FUZZ_SEED={seed} LIDAR_INS_FUZZ_FIRST={i} LIDAR_INS_FUZZ_INPUTS=1 \
                         cargo test --release --test fuzz {} -- --nocapture",
                        t.name
                    ));
                }
            }
        }
    }
    done.store(1, Ordering::Relaxed);
    CURRENT.with(|c| c.set((0, u64::MAX)));
    rep.elapsed_s = start.elapsed().as_secs_f64();
    rep.peak_rss_mb = peak_rss_mb();
    eprintln!("fuzz {}: {}", t.name, rep.json());
    for f in &rep.failures {
        eprintln!("fuzz {}: {f}", t.name);
    }
    rep
}

/// Run and assert the properties every target shares: no panic, no hang, bounded allocation.
pub fn fuzz(t: Target, check: impl FnMut(&[u8])) {
    let rep = run(&t, check);
    assert!(
        rep.seeds_reaching > 0,
        "fuzz {}: no seed gets through",
        t.name
    );
    assert!(
        rep.panics == 0 && rep.hangs == 0 && rep.over_alloc == 0,
        "fuzz {}: {} panics, {} hangs, {} over-allocations:\n{}",
        t.name,
        rep.panics,
        rep.hangs,
        rep.over_alloc,
        rep.failures.join("\n")
    );
}
