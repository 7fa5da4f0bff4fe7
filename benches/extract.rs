use criterion::{criterion_group, criterion_main, Criterion};
use lidar_ins::app::bench::bench_scans;
use lidar_ins::lidar::{Extractor, ExtractorConfig};

fn extract(c: &mut Criterion) {
    for (beams, fov) in [(721usize, 180.0), (1081, 270.0)] {
        let scans = bench_scans(beams, fov, 50);
        let mut ex = Extractor::new(ExtractorConfig::default()).unwrap();
        let mut out = Vec::new();
        let mut k = 0;
        c.bench_function(&format!("extract_{beams}_beams"), |b| {
            b.iter(|| {
                k = (k + 1) % scans.len();
                ex.extract(&scans[k], &mut out).lines
            })
        });
    }
}

criterion_group!(benches, extract);
criterion_main!(benches);
