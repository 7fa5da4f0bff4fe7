//! ROS 2 message definitions of the types this crate writes, as MCAP's `ros2msg` schema
//! encoding wants them (the MCAP spec's "ros2msg" profile, as `ros2 bag record` writes them):
//! the type's `.msg` text, then each type it uses, once, after a line of 80 `=` and
//! `MSG: pkg/Type`. Readers (Foxglove, `rosbags`) parse the CDR payloads from these alone.

pub const POSE_WITH_COVARIANCE_STAMPED: &str = "geometry_msgs/msg/PoseWithCovarianceStamped";

/// `(type, its own fields, the types it uses directly)`, interface names without `/msg/`.
const TYPES: &[(&str, &str, &[&str])] = &[
    (
        "nav_msgs/Odometry",
        "std_msgs/Header header\nstring child_frame_id\n\
         geometry_msgs/PoseWithCovariance pose\ngeometry_msgs/TwistWithCovariance twist\n",
        &[
            "std_msgs/Header",
            "geometry_msgs/PoseWithCovariance",
            "geometry_msgs/TwistWithCovariance",
        ],
    ),
    (
        "geometry_msgs/PoseWithCovarianceStamped",
        "std_msgs/Header header\ngeometry_msgs/PoseWithCovariance pose\n",
        &["std_msgs/Header", "geometry_msgs/PoseWithCovariance"],
    ),
    (
        "std_msgs/Header",
        "builtin_interfaces/Time stamp\nstring frame_id\n",
        &["builtin_interfaces/Time"],
    ),
    (
        "builtin_interfaces/Time",
        "int32 sec\nuint32 nanosec\n",
        &[],
    ),
    (
        "geometry_msgs/PoseWithCovariance",
        "geometry_msgs/Pose pose\nfloat64[36] covariance\n",
        &["geometry_msgs/Pose"],
    ),
    (
        "geometry_msgs/Pose",
        "geometry_msgs/Point position\ngeometry_msgs/Quaternion orientation\n",
        &["geometry_msgs/Point", "geometry_msgs/Quaternion"],
    ),
    (
        "geometry_msgs/Point",
        "float64 x\nfloat64 y\nfloat64 z\n",
        &[],
    ),
    (
        "geometry_msgs/Quaternion",
        "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n",
        &[],
    ),
    (
        "geometry_msgs/TwistWithCovariance",
        "geometry_msgs/Twist twist\nfloat64[36] covariance\n",
        &["geometry_msgs/Twist"],
    ),
    (
        "geometry_msgs/Twist",
        "geometry_msgs/Vector3 linear\ngeometry_msgs/Vector3 angular\n",
        &["geometry_msgs/Vector3"],
    ),
    (
        "geometry_msgs/Vector3",
        "float64 x\nfloat64 y\nfloat64 z\n",
        &[],
    ),
];

fn entry(name: &str) -> Option<&'static (&'static str, &'static str, &'static [&'static str])> {
    TYPES.iter().find(|(n, _, _)| *n == name)
}

/// The `ros2msg` schema text of `ty` (`pkg/msg/Type`), or `None` for a type not listed.
pub fn definition(ty: &str) -> Option<String> {
    let name = ty.replacen("/msg/", "/", 1);
    let (_, fields, _) = entry(&name)?;
    let mut text = fields.to_string();
    let mut done = vec![name.clone()];
    let mut todo: Vec<&str> = entry(&name)?.2.to_vec();
    while let Some(dep) = todo.first().copied() {
        todo.remove(0);
        if done.iter().any(|d| d == dep) {
            continue;
        }
        let (_, f, uses) = entry(dep)?;
        text.push_str(&format!("{}\nMSG: {dep}\n{f}", "=".repeat(80)));
        done.push(dep.to_string());
        todo.extend(uses.iter().copied());
    }
    Some(text)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_type_used_is_defined_once() {
        for (name, _, _) in TYPES {
            let text = definition(name).unwrap();
            for (dep, _, _) in TYPES {
                let n = text.matches(&format!("MSG: {dep}\n")).count();
                assert!(n <= 1, "{name}: {dep} defined {n} times");
            }
        }
        let odom = definition("nav_msgs/msg/Odometry").unwrap();
        assert_eq!(odom.matches("\nMSG: ").count(), 9, "{odom}");
        assert!(definition("nav_msgs/msg/Path").is_none());
    }
}
