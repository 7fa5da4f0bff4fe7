#!/usr/bin/env python3
"""Write a rosbag2 bag (MCAP or sqlite3, CDR) from a lidar-ins data log, with `rosbags`.

An independent implementation for tests/ros_bag.rs: this script does its own FRD/NED -> FLU/ENU
conversion (REP-103/105) and its own NED -> WGS84 geodesy (pymap3d), so the Rust import is
checked against code nobody here wrote the other half of.

Frames written to /tf_static: base_link -> imu_link (a pure offset IMU_IN_BASE), imu_link ->
laser_<name> for the first lidar and base_link -> laser_<name> (composed) for the others,
base_link -> gnss_link (the GNSS lever arm), base_link -> rear_axle (the wheel odometry's
rear-axle centre, yawed by WHEEL_YAW so the velocity must be rotated back). IMU in imu_link;
truth as nav_msgs/Odometry of imu_link in the ENU world `map`, whose origin is the datum.
Wheel speed (`--wheel`) on /wheel/odom as nav_msgs/Odometry (twist in child_frame_id) or
geometry_msgs/TwistWithCovarianceStamped (twist in header.frame_id), in rear_axle.

  write_rosbag.py LOG.jsonl OUT_DIR --storage mcap|sqlite3 --datum LAT LON H
                  [--stamp-offset-s S] [--faults] [--drop-frame FRAME] [--zstd]
                  [--wheel odometry|twist]
"""
import argparse
import itertools
import json
import math

import numpy as np
import pymap3d
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.rosbag2.enums import CompressionFormat, CompressionMode
from rosbags.typesys import Stores, get_typestore

TS = get_typestore(Stores.ROS2_HUMBLE)
T = TS.types
IMU_IN_BASE = np.array([0.2, 0.0, 0.1])  # imu_link origin in base_link (FLU), m
D = np.diag([1.0, -1.0, -1.0])  # FRD <-> FLU
M = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])  # NED <-> ENU
WHEEL_YAW = math.radians(30.0)  # rear_axle's x is yawed from imu_link's x (FLU, about z up)
Q_WHEEL = np.array([0.0, 0.0, math.sin(WHEEL_YAW / 2), math.cos(WHEEL_YAW / 2)])


def quat_to_mat(x, y, z, w):
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def mat_to_quat(r):
    """Shepperd's method; returns (x, y, z, w) with w >= 0."""
    t = np.trace(r)
    if t > 0:
        s = 2.0 * math.sqrt(1.0 + t)
        q = [(r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, s / 4]
    else:
        i = int(np.argmax(np.diag(r)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(1.0 + r[i, i] - r[j, j] - r[k, k])
        q = [0.0, 0.0, 0.0, (r[k, j] - r[j, k]) / s]
        q[i] = s / 4
        q[j] = (r[j, i] + r[i, j]) / s
        q[k] = (r[k, i] + r[i, k]) / s
    q = np.array(q)
    return q if q[3] >= 0 else -q


def stamp(t_ns):
    return T['builtin_interfaces/msg/Time'](sec=t_ns // 10**9, nanosec=t_ns % 10**9)


def header(t_ns, frame):
    return T['std_msgs/msg/Header'](stamp=stamp(t_ns), frame_id=frame)


def vec3(v):
    return T['geometry_msgs/msg/Vector3'](x=float(v[0]), y=float(v[1]), z=float(v[2]))


def quat(q):
    return T['geometry_msgs/msg/Quaternion'](x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3]))


def transform(t_ns, parent, child, t, q):
    return T['geometry_msgs/msg/TransformStamped'](
        header=header(t_ns, parent), child_frame_id=child,
        transform=T['geometry_msgs/msg/Transform'](translation=vec3(t), rotation=quat(q)))


def imu_msg(t_ns, rec):
    z9 = np.zeros(9)
    unknown = z9.copy()
    unknown[0] = -1.0  # REP-145: orientation not provided
    return T['sensor_msgs/msg/Imu'](
        header=header(t_ns, 'imu_link'), orientation=quat([0, 0, 0, 0]),
        orientation_covariance=unknown,
        angular_velocity=vec3(D @ np.array(rec['gyro'])), angular_velocity_covariance=z9,
        linear_acceleration=vec3(D @ np.array(rec['accel'])), linear_acceleration_covariance=z9)


def scan_msg(t_ns, s, frame):
    r = np.array(s['ranges'], dtype=np.float32)
    out = r.copy()
    out[r <= 0.0] = np.nan  # a dropout: no measurement
    out[r >= s['range_max']] = np.inf  # nothing within range
    n = len(r)
    return T['sensor_msgs/msg/LaserScan'](
        header=header(t_ns, frame), angle_min=s['angle_min'],
        angle_max=s['angle_min'] + (n - 1) * s['angle_increment'],
        angle_increment=s['angle_increment'], time_increment=s.get('time_increment_ns', 0) * 1e-9,
        scan_time=(s.get('scan_time_ns') or 50_000_000) * 1e-9,
        range_min=s['range_min'], range_max=s['range_max'], ranges=out,
        intensities=np.zeros(0, dtype=np.float32))


def fix_msg(t_ns, g, datum, status=0):
    n, e, d = g['p_g_ant']
    lat, lon, alt = pymap3d.ned2geodetic(n, e, d, *datum)
    cov = np.diag([g['sigma_h'] ** 2, g['sigma_h'] ** 2, g['sigma_v'] ** 2]).reshape(9)
    return T['sensor_msgs/msg/NavSatFix'](
        header=header(t_ns, 'gnss_link'),
        status=T['sensor_msgs/msg/NavSatStatus'](status=status, service=1),
        latitude=lat, longitude=lon, altitude=alt, position_covariance=cov,
        position_covariance_type=2)


def truth_msg(t_ns, tr):
    r_g_i = quat_to_mat(*tr['q_g_i'])
    q_enu_flu = mat_to_quat(M @ r_g_i @ D)
    v_flu = D @ r_g_i.T @ np.array(tr['v_g_i'])
    z36 = np.zeros(36)
    return T['nav_msgs/msg/Odometry'](
        header=header(t_ns, 'map'), child_frame_id='imu_link',
        pose=T['geometry_msgs/msg/PoseWithCovariance'](
            pose=T['geometry_msgs/msg/Pose'](
                position=T['geometry_msgs/msg/Point'](*[float(x) for x in M @ np.array(tr['p_g_i'])]),
                orientation=quat(q_enu_flu)),
            covariance=z36),
        twist=T['geometry_msgs/msg/TwistWithCovariance'](
            twist=T['geometry_msgs/msg/Twist'](linear=vec3(v_flu), angular=vec3([0, 0, 0])),
            covariance=z36))


def wheel_msg(t_ns, rec, kind):
    # the log's speed is the rear-axle centre's velocity along I's x (FRD x = FLU x); in the
    # yawed rear_axle frame that vector is R^T [speed, 0, 0]
    v_flu = quat_to_mat(*Q_WHEEL).T @ np.array([rec['speed_mps'], 0.0, 0.0])
    twist = T['geometry_msgs/msg/TwistWithCovariance'](
        twist=T['geometry_msgs/msg/Twist'](linear=vec3(v_flu), angular=vec3([0, 0, 0])),
        covariance=np.diag([0.02 ** 2] * 6).reshape(36))
    if kind == 'twist':
        return T['geometry_msgs/msg/TwistWithCovarianceStamped'](
            header=header(t_ns, 'rear_axle'), twist=twist)
    return T['nav_msgs/msg/Odometry'](
        header=header(t_ns, 'odom'), child_frame_id='rear_axle',
        pose=T['geometry_msgs/msg/PoseWithCovariance'](
            pose=T['geometry_msgs/msg/Pose'](
                position=T['geometry_msgs/msg/Point'](0.0, 0.0, 0.0), orientation=quat([0, 0, 0, 1])),
            covariance=np.zeros(36)),
        twist=twist)


def static_tf(t_ns, hdr, drop):
    tfs = [transform(t_ns, 'base_link', 'imu_link', IMU_IN_BASE, [0, 0, 0, 1])]
    for k, l in enumerate(hdr['lidars']):
        ex = l['extrinsics']
        r_flu_l = D @ quat_to_mat(*ex['q_i_l'])
        t_flu_l = D @ np.array(ex['p_i_l'])
        if k == 0:
            tfs.append(transform(t_ns, 'imu_link', f"laser_{l['name']}", t_flu_l, mat_to_quat(r_flu_l)))
        else:
            tfs.append(transform(t_ns, 'base_link', f"laser_{l['name']}", IMU_IN_BASE + t_flu_l,
                                 mat_to_quat(r_flu_l)))
    lever = D @ np.array(hdr['filter']['gnss_lever_arm'])
    tfs.append(transform(t_ns, 'base_link', 'gnss_link', IMU_IN_BASE + lever, [0, 0, 0, 1]))
    rear = D @ np.array(hdr['filter'].get('odometry', {}).get('rear_axle_m', [0.0, 0.0, 0.0]))
    tfs.append(transform(t_ns, 'base_link', 'rear_axle', IMU_IN_BASE + rear, Q_WHEEL))
    tfs = [t for t in tfs if t.child_frame_id != drop]
    return T['tf2_msgs/msg/TFMessage'](transforms=tfs)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument('log')
    ap.add_argument('out')
    ap.add_argument('--storage', choices=['mcap', 'sqlite3'], required=True)
    ap.add_argument('--datum', nargs=3, type=float, required=True)
    ap.add_argument('--stamp-offset-s', type=int, default=0)
    ap.add_argument('--faults', action='store_true')
    ap.add_argument('--drop-frame', default='')
    ap.add_argument('--zstd', action='store_true')
    ap.add_argument('--wheel', choices=['odometry', 'twist'])
    a = ap.parse_args()
    off = a.stamp_offset_s * 10**9
    plugin = StoragePlugin.MCAP if a.storage == 'mcap' else StoragePlugin.SQLITE3
    f = open(a.log)
    hdr = json.loads(f.readline())
    recs = (json.loads(x) for x in f if x.strip())
    first = next(recs)
    w = Writer(a.out, version=9, storage_plugin=plugin)
    if a.zstd:
        w.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    with w:
        c = {
            'tf': w.add_connection('/tf_static', 'tf2_msgs/msg/TFMessage', typestore=TS),
            'imu': w.add_connection('/imu/data', 'sensor_msgs/msg/Imu', typestore=TS),
            'gnss': w.add_connection('/gnss/fix', 'sensor_msgs/msg/NavSatFix', typestore=TS),
            'truth': w.add_connection('/ground_truth', 'nav_msgs/msg/Odometry', typestore=TS),
        }
        scans = [w.add_connection(f"/scan/{l['name']}", 'sensor_msgs/msg/LaserScan', typestore=TS)
                 for l in hdr['lidars']]
        wheel = w.add_connection('/wheel/odom', 'geometry_msgs/msg/PoseStamped', typestore=TS) \
            if a.faults else None
        wheel_type = {'odometry': 'nav_msgs/msg/Odometry',
                      'twist': 'geometry_msgs/msg/TwistWithCovarianceStamped'}.get(a.wheel)
        speed = w.add_connection('/wheel/odom', wheel_type, typestore=TS) if wheel_type else None

        def put(conn, msg, t_ns):
            w.write(conn, t_ns, TS.serialize_cdr(msg, conn.msgtype))

        t0 = off + (first['t_ns'] if 't_ns' in first else first['scan']['t_ns'])
        put(c['tf'], static_tf(t0, hdr, a.drop_frame), t0)
        n_imu = n_scan = n_gnss = 0
        for r in itertools.chain([first], recs):
            t = off + (r['t_ns'] if 't_ns' in r else r['scan']['t_ns'])
            kind = r['type']
            if kind == 'imu':
                n_imu += 1
                msg = imu_msg(t, r)
                if a.faults and n_imu == 500:
                    msg.angular_velocity.x = math.nan  # NaN in IMU
                put(c['imu'], msg, t)
                if a.faults and n_imu == 700:
                    put(c['imu'], msg, t)  # the same stamp again
                if a.faults and n_imu == 900:
                    put(c['imu'], imu_msg(t - 2 * 10**9 + 500_000, r), t)  # 2 s late
                if wheel is not None and n_imu % 20 == 0:
                    pose = T['geometry_msgs/msg/PoseStamped'](
                        header=header(t, 'odom'), pose=T['geometry_msgs/msg/Pose'](
                            position=T['geometry_msgs/msg/Point'](0.0, 0.0, 0.0),
                            orientation=quat([0, 0, 0, 1])))
                    put(wheel, pose, t)  # a mapped topic of the wrong type
            elif kind == 'scan':
                n_scan += 1
                k = r['sensor']
                msg = scan_msg(t, r['scan'], f"laser_{hdr['lidars'][k]['name']}")
                data = TS.serialize_cdr(msg, scans[k].msgtype)
                if a.faults and n_scan == 100:
                    data = data[: len(data) // 2]  # a truncated payload
                w.write(scans[k], t, data)
            elif kind == 'gnss':
                n_gnss += 1
                status = -1 if a.faults and n_gnss == 10 else 0
                put(c['gnss'], fix_msg(t, r, a.datum, status), t)
            elif kind == 'truth':
                put(c['truth'], truth_msg(t, r), t)
            elif kind == 'odom' and speed is not None:
                put(speed, wheel_msg(t, r, a.wheel), t)


if __name__ == '__main__':
    main()
