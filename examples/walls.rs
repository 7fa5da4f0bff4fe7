fn main() {
    let args: Vec<String> = std::env::args().collect();
    let sc = lidar_ins::sim::scenario::Scenario::load(&args[1]).unwrap();
    let trj = sc.trajectory().unwrap();
    let world = sc.world(&trj);
    for id in args[2..].iter().map(|s| s.parse::<u32>().unwrap()) {
        let w = world.walls.iter().find(|w| w.id == id).unwrap();
        println!(
            "{id}: n {:?} d {:.3} origin {:?} u {:?}",
            w.normal, w.d, w.extent.origin, w.extent.u
        );
    }
}
