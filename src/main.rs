fn main() {
    let r = lidar_ins::bench::extract(40);
    println!("{}", serde_json::to_string_pretty(&r).unwrap());
}
