//! Once warm, extraction allocates nothing per scan.

use lidar_ins::lidar::synth::{render, urban_scene, Scanner};
use lidar_ins::lidar::{Extractor, ExtractorConfig};
use rand::SeedableRng;
use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

struct Counting;
static ALLOCS: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.realloc(p, l, n) }
    }
}

#[global_allocator]
static A: Counting = Counting;

#[test]
fn no_allocation_per_scan_once_warm() {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let sc = Scanner::new(1081, 270.0, 40.0, 0.02);
    let scans: Vec<_> = (0..20)
        .map(|_| render(&urban_scene(), &sc, &mut rng).0)
        .collect();
    let mut ex = Extractor::new(ExtractorConfig::default()).unwrap();
    let mut out = Vec::new();
    for s in &scans {
        ex.extract(s, &mut out);
    }
    let before = ALLOCS.load(Ordering::Relaxed);
    let mut lines = 0;
    for s in &scans {
        lines += ex.extract(s, &mut out).lines;
    }
    let after = ALLOCS.load(Ordering::Relaxed);
    assert!(lines > 20 * 4);
    assert_eq!(after - before, 0, "allocations in 20 warm scans");
}
