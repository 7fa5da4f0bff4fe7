"""A ROS 2 participant of rmw_zenoh's wire format, written from its design document
(ros2/rmw_zenoh docs/design.md) with eclipse-zenoh and rosbags, for tests/ros_bridge.rs.

It builds every key expression itself (`<domain>/<topic>/<DDS type>/<RIHS01 hash>`, the hash
computed by rosbags' `hash_rihs01`), serializes every message with rosbags' CDR, attaches
rmw_zenoh's 33-byte attachment (seq i64 LE, source timestamp i64 LE, GID length 16, GID) and:

1. waits until the bridge's liveliness tokens show its subscriptions (`@ros2_lv/<domain>/**`);
2. publishes IMU samples, scans and fixes (the values written to --out), and faulty samples of
   each kind the bridge must refuse;
2b. serves /tf_static (base_link → a yawed rear_axle) only from a publication cache (a
   queryable on its key: design.md's TRANSIENT_LOCAL publisher), publishes one wheel Odometry
   before the bridge has asked for it (refused missing_frame), waits for the bridge's query,
   then publishes wheel Odometry in rear_axle, with the forward speed of the IMU frame (base_link)
   computed here from the quaternion, and faulty wheel samples;
3. takes the bridge's Odometry, PoseWithCovarianceStamped, /tf and DiagnosticArray, decoded by
   rosbags, with their attachments;
4. writes everything as JSON to --out: the values sent (with pymap3d's NED of each fix), the
   values received, the tokens and the type hashes.
"""

import argparse
import json
import math
import struct
import sys
import time

import numpy as np
import pymap3d
import zenoh
from rosbags.typesys import Stores, get_typestore

TS = get_typestore(Stores.ROS2_JAZZY)
T = TS.types
T0_S = 1_700_000_000
DATUM = (37.4275, -122.1697, 30.0)
TYPES = ['sensor_msgs/msg/Imu', 'sensor_msgs/msg/LaserScan', 'sensor_msgs/msg/NavSatFix',
         'nav_msgs/msg/Odometry', 'geometry_msgs/msg/TwistWithCovarianceStamped',
         'geometry_msgs/msg/PoseWithCovarianceStamped',
         'tf2_msgs/msg/TFMessage', 'diagnostic_msgs/msg/DiagnosticArray']


def dds_name(ros_type):
    pkg, kind, name = ros_type.split('/')
    return f'{pkg}::{kind}::dds_::{name}_'


def key(domain, topic, ros_type, hash_=None):
    return f'{domain}/{topic.lstrip("/")}/{dds_name(ros_type)}/{hash_ or TS.hash_rihs01(ros_type)}'


def attachment(seq, gid):
    return struct.pack('<qqB', seq, time.time_ns(), 16) + gid


def parse_attachment(b):
    if len(b) < 17:
        return {'len': len(b)}
    seq, ts, n = struct.unpack('<qqB', b[:17])
    return {'seq': seq, 'stamp_ns': ts, 'gid_len': n, 'gid': b[17:].hex(), 'len': len(b)}


def stamp(t_ns):
    return T['builtin_interfaces/msg/Time'](sec=t_ns // 10**9, nanosec=t_ns % 10**9)


def header(t_ns, frame):
    return T['std_msgs/msg/Header'](stamp=stamp(t_ns), frame_id=frame)


def vec3(v):
    return T['geometry_msgs/msg/Vector3'](x=float(v[0]), y=float(v[1]), z=float(v[2]))


def imu(t_ns, gyro, accel):
    z9 = np.zeros(9)
    unknown = z9.copy()
    unknown[0] = -1.0
    q = T['geometry_msgs/msg/Quaternion'](x=0.0, y=0.0, z=0.0, w=0.0)
    m = T['sensor_msgs/msg/Imu'](
        header=header(t_ns, 'imu_link'), orientation=q, orientation_covariance=unknown,
        angular_velocity=vec3(gyro), angular_velocity_covariance=z9,
        linear_acceleration=vec3(accel), linear_acceleration_covariance=z9)
    return bytes(TS.serialize_cdr(m, 'sensor_msgs/msg/Imu'))


def scan(t_ns, ranges):
    n = len(ranges)
    a0, inc = np.float32(-math.pi / 2), np.float32(math.pi / (n - 1))
    m = T['sensor_msgs/msg/LaserScan'](
        header=header(t_ns, 'laser_front'), angle_min=float(a0),
        angle_max=float(a0 + (n - 1) * inc), angle_increment=float(inc), time_increment=0.0,
        scan_time=0.05, range_min=0.1, range_max=30.0,
        ranges=np.array(ranges, dtype=np.float32), intensities=np.zeros(0, dtype=np.float32))
    return bytes(TS.serialize_cdr(m, 'sensor_msgs/msg/LaserScan')), float(a0), float(inc)


def fix(t_ns, lat, lon, alt, status=0):
    cov = np.diag([1.0, 4.0, 9.0]).reshape(9)  # ENU: σ_E 1 m, σ_N 2 m, σ_U 3 m
    m = T['sensor_msgs/msg/NavSatFix'](
        header=header(t_ns, 'gnss_link'),
        status=T['sensor_msgs/msg/NavSatStatus'](status=status, service=1),
        latitude=lat, longitude=lon, altitude=alt, position_covariance=cov,
        position_covariance_type=2)
    return bytes(TS.serialize_cdr(m, 'sensor_msgs/msg/NavSatFix'))


def odometry(t_ns, child, v):
    z36 = np.zeros(36)
    pose = T['geometry_msgs/msg/Pose'](
        position=T['geometry_msgs/msg/Point'](x=0.0, y=0.0, z=0.0),
        orientation=T['geometry_msgs/msg/Quaternion'](x=0.0, y=0.0, z=0.0, w=1.0))
    twist = T['geometry_msgs/msg/Twist'](linear=vec3(v), angular=vec3([0.0, 0.0, 0.1]))
    m = T['nav_msgs/msg/Odometry'](
        header=header(t_ns, 'odom'), child_frame_id=child,
        pose=T['geometry_msgs/msg/PoseWithCovariance'](pose=pose, covariance=z36),
        twist=T['geometry_msgs/msg/TwistWithCovariance'](twist=twist, covariance=z36))
    return bytes(TS.serialize_cdr(m, 'nav_msgs/msg/Odometry'))


def tf_message(transforms):
    """A TFMessage of (parent, child, translation, quaternion [x, y, z, w]) tuples."""
    out = []
    for parent, child, t, q in transforms:
        tr = T['geometry_msgs/msg/Transform'](
            translation=vec3(t),
            rotation=T['geometry_msgs/msg/Quaternion'](x=q[0], y=q[1], z=q[2], w=q[3]))
        out.append(T['geometry_msgs/msg/TransformStamped'](
            header=header(0, parent), child_frame_id=child, transform=tr))
    return bytes(TS.serialize_cdr(T['tf2_msgs/msg/TFMessage'](transforms=out),
                                  'tf2_msgs/msg/TFMessage'))


def rotation(q):
    """The rotation matrix of a unit quaternion [x, y, z, w] (p_parent = R p_child)."""
    x, y, z, w = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


REAR_AXLE_YAW = 0.3  # rad, rear_axle about base_link's z (FLU)
REAR_AXLE_Q = [0.0, 0.0, math.sin(REAR_AXLE_YAW / 2), math.cos(REAR_AXLE_YAW / 2)]
REAR_AXLE_T = [-1.2, 0.1, 0.3]  # m, FLU in base_link
GNSS_T = [0.5, 0.0, 1.5]


class StaticTfCache:
    """A TRANSIENT_LOCAL /tf_static publisher as design.md has it: its publication cache, a
    queryable on the topic's key answering with the sample it holds (attachment included)."""

    def __init__(self, session, d):
        self.key = key(d, '/tf_static', 'tf2_msgs/msg/TFMessage')
        self.payload = tf_message([('base_link', 'rear_axle', REAR_AXLE_T, REAR_AXLE_Q),
                                   ('base_link', 'gnss_link', GNSS_T, [0.0, 0.0, 0.0, 1.0])])
        self.att = attachment(1, bytes(range(100, 116)))
        self.queries = 0
        self.queryable = session.declare_queryable(self.key, self.on_query)

    def on_query(self, q):
        self.queries += 1
        q.reply(self.key, self.payload, attachment=self.att)


def publish_wheel(session, d, cache):
    """One Odometry before /tf_static is known (missing_frame), then, once the bridge asked the
    cache, 8 in rear_axle, slowing through zero to reversing, sideways 0.4–0.75 m/s."""
    k_odo = key(d, '/wheel/odom', 'nav_msgs/msg/Odometry')
    gid = bytes(range(32, 48))
    t0 = T0_S * 10**9 + 3
    session.put(k_odo, odometry(t0, 'rear_axle', [1.0, 0.0, 0.0]), attachment=attachment(1, gid))
    deadline = time.time() + 10.0
    while cache.queries == 0 and time.time() < deadline:
        time.sleep(0.05)
    if cache.queries == 0:
        sys.exit('the bridge never asked the /tf_static cache')
    time.sleep(0.5)  # the reply reaches the bridge
    r = rotation(REAR_AXLE_Q)
    sent = []
    for k in range(8):
        t_ns = t0 + (k + 1) * 20_000_000
        v = [3.0 - 0.8 * k, 0.4 + 0.05 * k, 0.05]
        session.put(k_odo, odometry(t_ns, 'rear_axle', v), attachment=attachment(k + 2, gid))
        sent.append({'t_ns': t_ns, 'v_flu': v, 'speed_mps': float((r @ np.array(v))[0])})
    t = t0 + 10**9
    session.put(k_odo, odometry(t, 'rear_axle', [float('nan'), 0.0, 0.0]),
                attachment=attachment(20, gid))  # non_finite
    session.put(k_odo, odometry(t, 'rear_axle', [150.0, 0.0, 0.0]),
                attachment=attachment(21, gid))  # invalid: beyond 100 m/s
    session.put(k_odo, odometry(t, 'rear_axle', [1.0, 0.0, 0.0])[:60],
                attachment=attachment(22, gid))  # decode
    session.put(key(d, '/tf_static', 'tf2_msgs/msg/TFMessage'),
                tf_message([('base_link', 'rear_axle', [0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0])]),
                attachment=attachment(2, bytes(range(100, 116))))  # bad_transform
    bad = {('/wheel/odom', 'missing_frame'): 1, ('/wheel/odom', 'non_finite'): 1,
           ('/wheel/odom', 'invalid'): 1, ('/wheel/odom', 'decode'): 1,
           ('/tf_static', 'bad_transform'): 1}
    return sent, bad


def open_session(endpoint):
    conf = zenoh.Config()
    conf.insert_json5('mode', '"peer"')
    conf.insert_json5('connect/endpoints', json.dumps([endpoint]))
    conf.insert_json5('listen/endpoints', '[]')
    conf.insert_json5('scouting/multicast/enabled', 'false')
    conf.insert_json5('scouting/gossip/enabled', 'false')
    return zenoh.open(conf)


def wait_for_tokens(session, domain, want, timeout_s=20.0):
    """The graph's tokens, once every (kind, topic) of `want` has one (design.md: the
    entity kind is chunk 5, the mangled topic chunk 9)."""
    deadline = time.time() + timeout_s
    while time.time() < deadline:
        keys = [str(r.ok.key_expr) for r in session.liveliness().get(f'@ros2_lv/{domain}/**')
                if r.ok is not None]
        seen = {(k.split('/')[5], k.split('/')[9].replace('%', '/')) for k in keys
                if len(k.split('/')) > 9}
        if want <= seen:
            return keys
        time.sleep(0.1)
    sys.exit(f'no tokens for {want - seen} within {timeout_s} s')


class Collector:
    def __init__(self, session, k, ros_type):
        self.items = []
        self.ros_type = ros_type
        self.sub = session.declare_subscriber(k, self.on_sample)

    def on_sample(self, s):
        att = s.attachment.to_bytes() if s.attachment is not None else b''
        msg = TS.deserialize_cdr(s.payload.to_bytes(), self.ros_type)
        self.items.append((str(s.key_expr), att, msg))


def odometry_json(m):
    p, q = m.pose.pose.position, m.pose.pose.orientation
    return {'sec': m.header.stamp.sec, 'nanosec': m.header.stamp.nanosec,
            'frame_id': m.header.frame_id, 'child_frame_id': m.child_frame_id,
            'position': [p.x, p.y, p.z], 'orientation': [q.x, q.y, q.z, q.w],
            'pose_covariance': list(map(float, m.pose.covariance)),
            'linear': [m.twist.twist.linear.x, m.twist.twist.linear.y, m.twist.twist.linear.z],
            'angular': [m.twist.twist.angular.x, m.twist.twist.angular.y,
                        m.twist.twist.angular.z],
            'twist_covariance': list(map(float, m.twist.covariance))}


def pose_json(m):
    p, q = m.pose.pose.position, m.pose.pose.orientation
    return {'sec': m.header.stamp.sec, 'nanosec': m.header.stamp.nanosec,
            'frame_id': m.header.frame_id, 'position': [p.x, p.y, p.z],
            'orientation': [q.x, q.y, q.z, q.w], 'covariance': list(map(float, m.pose.covariance))}


def tf_json(m):
    out = []
    for t in m.transforms:
        tr, r = t.transform.translation, t.transform.rotation
        out.append({'sec': t.header.stamp.sec, 'nanosec': t.header.stamp.nanosec,
                    'parent': t.header.frame_id, 'child': t.child_frame_id,
                    'translation': [tr.x, tr.y, tr.z], 'rotation': [r.x, r.y, r.z, r.w]})
    return out


def diag_json(m):
    return [{'level': int(s.level), 'name': s.name, 'message': s.message,
             'values': {kv.key: kv.value for kv in s.values}} for s in m.status]


def publish_good(session, d, rng):
    """IMU 200 Hz, 5 scans, 5 fixes; one IMU sequence number skipped (a lost sample)."""
    gid_imu, gid_scan, gid_fix = (bytes(rng.integers(0, 256, 16, dtype=np.uint8)) for _ in range(3))
    sent = {'imu': [], 'scans': [], 'fixes': []}
    seq = 0
    for k in range(50):
        t_ns = T0_S * 10**9 + k * 5_000_000
        gyro = rng.normal(0.0, 0.3, 3) + np.array([0.01, 0.02, 0.03])
        accel = rng.normal(0.0, 1.0, 3) + np.array([0.5, -0.25, 9.81])
        seq += 2 if k == 25 else 1
        session.put(key(d, '/imu/data', 'sensor_msgs/msg/Imu'), imu(t_ns, gyro, accel),
                    attachment=attachment(seq, gid_imu))
        sent['imu'].append({'t_ns': t_ns, 'gyro': list(gyro), 'accel': list(accel)})
    for k in range(5):
        t_ns = T0_S * 10**9 + k * 50_000_000 + 1
        r = [float(np.float32(x)) for x in rng.uniform(1.0, 20.0, 181)]
        r[3], r[4], r[5] = float('nan'), float('inf'), 40.0
        payload, a0, inc = scan(t_ns, r)
        session.put(key(d, '/scan/front', 'sensor_msgs/msg/LaserScan'), payload,
                    attachment=attachment(k + 1, gid_scan))
        sent['scans'].append({'t_ns': t_ns, 'ranges': [x if math.isfinite(x) else None for x in r],
                              'angle_min': a0, 'angle_increment': inc})
    for k in range(5):
        t_ns = T0_S * 10**9 + k * 100_000_000 + 7
        lat, lon, alt = DATUM[0] + 1e-4 * (k + 1), DATUM[1] - 2e-4 * k, DATUM[2] + 0.5 * k
        session.put(key(d, '/gnss/fix', 'sensor_msgs/msg/NavSatFix'), fix(t_ns, lat, lon, alt),
                    attachment=attachment(k + 1, gid_fix))
        ned = pymap3d.geodetic2ned(lat, lon, alt, *DATUM)
        sent['fixes'].append({'t_ns': t_ns, 'ned': [float(x) for x in ned]})
    return sent


def publish_bad(session, d):
    """One sample per refusal the bridge must count (a publisher of their own)."""
    gid, n = bytes(range(16)), iter(range(1, 100))
    t = T0_S * 10**9 + 10**9
    good_imu = imu(t, [0.1, 0.2, 0.3], [0.0, 0.0, 9.8])
    k_imu = key(d, '/imu/data', 'sensor_msgs/msg/Imu')
    session.put(k_imu, good_imu[:40], attachment=attachment(next(n), gid))  # decode
    session.put(k_imu, imu(t, [float('nan'), 0.0, 0.0], [0.0, 0.0, 9.8]),
                attachment=attachment(next(n), gid))  # non_finite
    session.put(k_imu, good_imu, attachment=b'\x01' * 10)  # attachment: 10 bytes
    session.put(k_imu, good_imu)  # attachment: none
    session.put(key(d, '/imu/data', 'sensor_msgs/msg/Imu', 'RIHS01_' + '0' * 64), good_imu,
                attachment=attachment(next(n), gid))  # type_hash
    session.put(key(d, '/imu/data', 'sensor_msgs/msg/LaserScan'), good_imu,
                attachment=attachment(next(n), gid))  # unknown_type
    payload, _, _ = scan(t, [5.0] * 181)
    session.put(key(d, '/scan/front', 'sensor_msgs/msg/LaserScan'), b'\x00\x07' + payload[2:],
                attachment=attachment(next(n), gid))  # decode: another encapsulation
    session.put(key(d, '/gnss/fix', 'sensor_msgs/msg/NavSatFix'),
                fix(t, DATUM[0], DATUM[1], DATUM[2], status=-1),
                attachment=attachment(next(n), gid))  # no_fix
    return {('/imu/data', 'decode'): 1, ('/imu/data', 'non_finite'): 1,
            ('/imu/data', 'attachment'): 2, ('/imu/data', 'type_hash'): 1,
            ('/imu/data', 'unknown_type'): 1, ('/scan/front', 'decode'): 1,
            ('/gnss/fix', 'no_fix'): 1}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument('--connect', required=True)
    ap.add_argument('--out', required=True)
    ap.add_argument('--domain', type=int, default=0)
    ap.add_argument('--count', type=int, default=20)
    a = ap.parse_args()
    d = a.domain
    session = open_session(a.connect)
    outs = {'odometry': ('/lidar_ins/odometry', 'nav_msgs/msg/Odometry'),
            'pose': ('/lidar_ins/pose', 'geometry_msgs/msg/PoseWithCovarianceStamped'),
            'tf': ('/tf', 'tf2_msgs/msg/TFMessage'),
            'diagnostics': ('/diagnostics', 'diagnostic_msgs/msg/DiagnosticArray')}
    cols = {n: Collector(session, key(d, t, ty), ty) for n, (t, ty) in outs.items()}
    want = {('MS', t) for t in ('/imu/data', '/scan/front', '/gnss/fix', '/wheel/odom',
                                '/tf_static')}
    want |= {('MP', t) for t, _ in outs.values()}
    tokens = wait_for_tokens(session, d, want)
    time.sleep(0.3)
    rng = np.random.default_rng(11)
    sent = publish_good(session, d, rng)
    bad = publish_bad(session, d)
    cache = StaticTfCache(session, d)
    sent['wheel'], bad_wheel = publish_wheel(session, d, cache)
    bad.update(bad_wheel)
    deadline = time.time() + 20.0
    while time.time() < deadline and (min(len(cols[n].items) for n in ('odometry', 'pose', 'tf'))
                                      < a.count or not cols['diagnostics'].items):
        time.sleep(0.05)
    conv = {'odometry': odometry_json, 'pose': pose_json, 'tf': tf_json, 'diagnostics': diag_json}
    received = {n: [{'key': k, 'attachment': parse_attachment(att), 'msg': conv[n](m)}
                    for k, att, m in c.items[:max(a.count, 1)]] for n, c in cols.items()}
    # let the bridge take the last samples before the test stops it
    time.sleep(0.5)
    out = {'hashes': {t: TS.hash_rihs01(t) for t in TYPES}, 'tokens': tokens, 'sent': sent,
           'static_tf': {'queries': cache.queries, 'rear_axle_yaw': REAR_AXLE_YAW,
                         'rear_axle_t': REAR_AXLE_T, 'gnss_t': GNSS_T},
           'bad': [[t, r, c] for (t, r), c in bad.items()], 'received': received}
    with open(a.out, 'w') as f:
        json.dump(out, f)
    session.close()


if __name__ == '__main__':
    main()
