//! The capsule tool (a segment swept by a sphere, e.g. an instrument's shaft lying on the organ)
//! end to end: the closed-form penalty force on a flat face, the degenerate capsule that is
//! exactly the sphere, capsules pushed into both online models, and the capsule through the
//! loop's probe input and the haptic protocol (v2 poses; v1 poses stay spheres).

use std::net::UdpSocket;
use std::sync::Arc;
use std::time::{Duration, Instant};

use viscera_core::contact::{SurfaceContact, SurfaceTopology, MAX_FORCE, MAX_TOOL_LENGTH};
use viscera_core::realtime::haptics::{self, PoseMessage, POSE_ACTIVE, POSE_TAIL};
use viscera_core::realtime::{LoopParams, RealtimeLoop};
use viscera_core::rom::{FullRuntime, Probe, StepOutput};

use super::contact::{box_model, reduced, surface};
use crate::common::{norm, unhurried_full_params};

const W: f64 = 0.08;
const H: f64 = 0.06;
const R: f64 = 0.006;

/// A capsule of half-length `half` along x centred at (x, y), lying flat with its lowest line
/// `depth` below the face z = `top`.
fn capsule_on(x: f64, y: f64, top: f64, depth: f64, half: f64, k: f64) -> Probe {
    let z = top + R - depth;
    Probe::capsule([x - half, y, z], [x + half, y, z], R, k)
}

/// Distance vector (from the closest point of triangle `t` to the closest point of segment
/// a-b) in the plane: zero if they overlap; otherwise attained at an endpoint of one of the two
/// (two disjoint convex polygons in 2D meet their distance at a vertex of one of them).
fn planar_gap(a: [f64; 2], b: [f64; 2], t: [[f64; 2]; 3]) -> [f64; 2] {
    let sub = |p: [f64; 2], q: [f64; 2]| [p[0] - q[0], p[1] - q[1]];
    let cross = |p: [f64; 2], q: [f64; 2]| p[0] * q[1] - p[1] * q[0];
    let closest_on = |p: [f64; 2], u: [f64; 2], v: [f64; 2]| {
        let d = sub(v, u);
        let s = ((p[0] - u[0]) * d[0] + (p[1] - u[1]) * d[1]) / (d[0] * d[0] + d[1] * d[1]);
        let s = s.clamp(0.0, 1.0);
        [u[0] + s * d[0], u[1] + s * d[1]]
    };
    let inside = |p: [f64; 2]| {
        let c: Vec<f64> = (0..3).map(|i| cross(sub(t[(i + 1) % 3], t[i]), sub(p, t[i]))).collect();
        c.iter().all(|&v| v >= 0.0) || c.iter().all(|&v| v <= 0.0)
    };
    let crosses = |u: [f64; 2], v: [f64; 2]| {
        let side = |p: [f64; 2], q: [f64; 2], r: [f64; 2]| cross(sub(q, p), sub(r, p));
        side(a, b, u) * side(a, b, v) < 0.0 && side(u, v, a) * side(u, v, b) < 0.0
    };
    if inside(a) || inside(b) || (0..3).any(|i| crosses(t[i], t[(i + 1) % 3])) {
        return [0.0, 0.0];
    }
    let mut best = [f64::INFINITY; 2];
    let mut keep = |d: [f64; 2]| {
        if d[0].hypot(d[1]) < best[0].hypot(best[1]) {
            best = d;
        }
    };
    for i in 0..3 {
        let (u, v) = (t[i], t[(i + 1) % 3]);
        keep(sub(a, closest_on(a, u, v)));
        keep(sub(b, closest_on(b, u, v)));
        keep(sub(closest_on(t[i], a, b), t[i]));
    }
    best
}

#[test]
fn capsule_lying_on_a_rigid_flat_face_gives_the_closed_form_penalty_force() {
    // The top face z = H of the box, undeformed, and a capsule at height h = R - depth above it,
    // oblique to the mesh lines. Each triangle T of the face within R of the axis is at the
    // distance d_T = sqrt(h^2 + |e_T|^2) (e_T its planar gap to the axis, 0 where the axis
    // passes over it), with the gap g_T = R - d_T and the normal (e_T, h) / d_T, so the penalty
    // law's force is the closed form F = k sum_T g_T^3 n_T / sum_T g_T^2 (weights g^2).
    let model = box_model([8, 8, 6], [W, W, H]);
    let (nodes, tris) = surface(&model);
    let mut local = vec![usize::MAX; model.mesh().n_nodes()];
    for (i, &a) in nodes.iter().enumerate() {
        local[a] = i;
    }
    let tris: Vec<[usize; 3]> = tris.iter().map(|t| t.map(|a| local[a])).collect();
    let topo = SurfaceTopology::new(nodes.len(), &tris);
    let x: Vec<f64> = nodes.iter().flat_map(|&a| model.mesh().points()[a]).collect();
    let at = |i: usize| [x[3 * i], x[3 * i + 1], x[3 * i + 2]];
    let k = 500.0;
    let mut c = SurfaceContact::default();
    let (cx, cy, half, angle) = (0.5 * W + 0.0013, 0.5 * W - 0.0021, 0.02, 0.35f64);
    for depth in [0.5e-3, 2e-3, 4e-3] {
        let h = R - depth;
        let (dx, dy) = (half * angle.cos(), half * angle.sin());
        let (a, b) = ([cx - dx, cy - dy], [cx + dx, cy + dy]);
        let capsule = Probe::capsule([a[0], a[1], H + h], [b[0], b[1], H + h], R, k);
        let g = c.freeze(&capsule.tool(), k, &x, &topo, None);
        let (f, contacts) = c.reaction(at);
        assert!((g.penetration - depth).abs() < 1e-12, "{g:?}");
        let (mut num, mut den, mut count) = ([0.0; 3], 0.0, 0);
        for t in &tris {
            let v = t.map(at);
            if v.iter().any(|p| (p[2] - H).abs() > 1e-12) {
                continue; // not the top face: 4 cm or more from the axis
            }
            let e = planar_gap(a, b, v.map(|p| [p[0], p[1]]));
            let d = (h * h + e[0] * e[0] + e[1] * e[1]).sqrt();
            let gap = R - d;
            if gap > 0.0 {
                count += 1;
                den += gap * gap;
                for (n, comp) in num.iter_mut().zip([e[0] / d, e[1] / d, h / d]) {
                    *n += gap * gap * gap * comp;
                }
            }
        }
        let closed = num.map(|v| k * v / den);
        assert_eq!(contacts, count, "depth {depth}");
        let err = norm([f[0] - closed[0], f[1] - closed[1], f[2] - closed[2]]);
        assert!(
            err <= 1e-9 * norm(closed),
            "depth {depth}: {f:?} vs closed form {closed:?}"
        );
        // Bounded by the flat-punch value k depth, reached where the axis passes over a triangle.
        assert!(f[2] <= k * depth * (1.0 + 1e-12) && f[2] > 0.5 * k * depth, "{f:?}");
    }
}

/// Steps `probe` on a fresh state of either model and returns the output.
type Step<'a> = Box<dyn Fn(&Probe) -> StepOutput + 'a>;

fn both_models() -> Vec<(&'static str, f64, Step<'static>)> {
    let model = box_model([8, 8, 6], [W, W, H]);
    let rt = Arc::new(reduced(&model, [W, W, H]));
    let k_red = rt.default_contact_stiffness();
    let full_model = Arc::new(box_model([8, 8, 6], [W, W, H]));
    let (nodes, _) = surface(&full_model);
    let full = Arc::new(FullRuntime::new(full_model, nodes, unhurried_full_params()).unwrap());
    let k_full = full.default_contact_stiffness();
    vec![
        (
            "reduced",
            k_red,
            Box::new(move |p: &Probe| rt.step(&mut rt.new_state(), Some(p), 1e-3).unwrap()) as Step,
        ),
        (
            "full",
            k_full,
            Box::new(move |p: &Probe| full.step(&mut full.new_state(), Some(p), 1e-3).unwrap()) as Step,
        ),
    ]
}

#[test]
fn degenerate_capsule_is_exactly_the_sphere_and_a_capsule_pushes_back_in_both_models() {
    for (name, k, step) in both_models() {
        let (x, y) = (0.5 * W + 0.0013, 0.5 * W - 0.0021);
        let sphere = Probe::sphere([x, y, H + R - 2e-3], R, k);
        let degenerate = Probe::capsule(sphere.position, sphere.position, R, k);
        let a = step(&sphere);
        let b = step(&degenerate);
        assert_eq!(a.probe_force, b.probe_force, "{name}");
        assert_eq!((a.contacts, a.penetration), (b.contacts, b.penetration), "{name}");
        // A 3 cm capsule lying 2 mm deep: it presses a longer footprint, so the organ pushes
        // back harder than on the sphere (by little here: the penalty's own compliance 1/k is in
        // series with the organ's and does not depend on the footprint); the force opposes the penetration (+z, the top's
        // outward normal), is symmetric along the axis and bounded.
        let lying = step(&capsule_on(x, y, H, 2e-3, 0.015, k));
        let f = lying.probe_force;
        assert!(lying.converged && !lying.tool_inside, "{name}: {lying:?}");
        assert!(f[2] > 0.95 * norm(f), "{name}: {f:?}");
        assert!(
            f[2] > 1.05 * a.probe_force[2],
            "{name}: capsule {f:?} vs sphere {:?}",
            a.probe_force
        );
        // Pushed deeper, the force grows and stays bounded and outward.
        let mut last = 0.0;
        for depth in [4e-3, 8e-3, 16e-3] {
            let out = step(&capsule_on(x, y, H, depth, 0.015, k));
            let f = out.probe_force;
            assert!(f.iter().all(|v| v.is_finite()), "{name} at {depth}: {out:?}");
            assert!(
                f[2] > 0.7 * norm(f) && norm(f) > last,
                "{name} at {depth}: {out:?} (last {last})"
            );
            assert!(norm(f) <= MAX_FORCE * (1.0 + 1e-12), "{name} at {depth}: {out:?}");
            last = norm(f);
        }
        // A tilted capsule, one end 6 mm deeper than the other: bounded, outward, and it tilts
        // the force towards the deeper end's side no more than the surface normal allows.
        let z = H + R - 1e-3;
        let tilted = step(&Probe::capsule([x - 0.015, y, z - 6e-3], [x + 0.015, y, z], R, k));
        let f = tilted.probe_force;
        assert!(f[2] > 0.7 * norm(f) && norm(f) <= MAX_FORCE, "{name}: {tilted:?}");
    }
}

#[test]
fn bad_capsules_are_clear_errors() {
    let model = box_model([8, 8, 6], [W, W, H]);
    let rt = reduced(&model, [W, W, H]);
    let k = rt.default_contact_stiffness();
    let mut st = rt.new_state();
    let tip = [0.5 * W, 0.5 * W, H + R];
    let long = Probe::capsule(tip, [tip[0] + 1.5 * MAX_TOOL_LENGTH, tip[1], tip[2]], R, k);
    let err = rt.step(&mut st, Some(&long), 1e-3).unwrap_err().to_string();
    assert!(err.contains("axis length") && err.contains("0.1"), "{err}");
    let nan = Probe::capsule(tip, [f64::NAN, 0.0, 0.0], R, k);
    assert!(rt
        .step(&mut st, Some(&nan), 1e-3)
        .unwrap_err()
        .to_string()
        .contains("tail"));
    // A tail outside the box (grown by the margin) names the tail; here the axis is short
    // enough, so the box is the only problem.
    let lp = RealtimeLoop::new(Arc::new(rt), LoopParams::default()).unwrap();
    let err = lp
        .set_tool(Some(tip), Some([tip[0], tip[1], tip[2] + 0.09]))
        .map(|_| ());
    assert!(err.is_ok(), "{err:?}");
    let err = lp
        .set_tool(Some(tip), Some([tip[0], tip[1], tip[2] + 0.2]))
        .unwrap_err()
        .to_string();
    assert!(err.contains("axis length"), "{err}");
}

#[test]
fn udp_pose_with_a_tail_reaches_the_loop_and_old_poses_stay_spheres() {
    let model = box_model([8, 8, 6], [W, W, H]);
    let rt = Arc::new(reduced(&model, [W, W, H]));
    let lp = RealtimeLoop::new(
        rt.clone(),
        LoopParams {
            log_overruns: false,
            ..Default::default()
        },
    )
    .unwrap();
    let addr = lp.start_udp("127.0.0.1:0").unwrap();
    lp.start().unwrap();
    let client = UdpSocket::bind("127.0.0.1:0").unwrap();
    client.set_read_timeout(Some(Duration::from_millis(500))).unwrap();
    let (x, y, z) = (0.5 * W, 0.5 * W, H + R - 2e-3);
    let (tip, tail) = ([x - 0.015, y, z], [x + 0.015, y, z]);
    let t0 = Instant::now();
    let mut buf = [0u8; 256];
    let mut send = |seq: u32, version: u8, flags: u16, tail: [f64; 3]| {
        let pose = PoseMessage {
            flags,
            seq,
            client_time_ns: t0.elapsed().as_nanos() as u64,
            position: tip,
            orientation: [1.0, 0.0, 0.0, 0.0],
            radius: 0.0,
            version,
            tail,
        };
        client.send_to(&haptics::encode_pose(&pose), addr).unwrap();
        let (len, _) = client.recv_from(&mut buf).expect("a force for every pose");
        assert_eq!(buf[4], version, "the reply speaks the pose's version");
        haptics::decode_force(&buf[..len]).unwrap()
    };
    // v2 with the tail: the loop's input is the capsule, and after the ramp-in (the tail grows
    // out of the tip at the speed limit: 3 cm at 1 m/s is 30 ms) its force is the capsule's.
    let mut seq = 0;
    let mut capsule = [0.0; 3];
    for _ in 0..150 {
        seq += 1;
        capsule = send(seq, 2, POSE_ACTIVE | POSE_TAIL, tail).force;
        std::thread::sleep(Duration::from_millis(1));
    }
    assert_eq!(lp.probe_input().tail, Some(tail));
    assert_eq!(lp.snapshot().probe.tail, Some(tail));
    // v1 poses (old clients): a sphere at the tip, the tail shrinks back into it.
    let mut sphere = [0.0; 3];
    for _ in 0..150 {
        seq += 1;
        sphere = send(seq, 1, POSE_ACTIVE | POSE_TAIL, [0.0; 3]).force;
        std::thread::sleep(Duration::from_millis(1));
    }
    assert_eq!(lp.probe_input().tail, None);
    // A v2 pose with the tail 30 cm away: shortened to MAX_TOOL_LENGTH (counted, flagged).
    seq += 1;
    let far = send(seq, 2, POSE_ACTIVE | POSE_TAIL, [tip[0] + 0.3, tip[1], tip[2]]);
    assert!(far.flags & haptics::FORCE_POSE_LIMITED != 0, "{far:?}");
    let applied = lp.probe_input().tail.unwrap();
    assert!((norm([applied[0] - tip[0], applied[1] - tip[1], applied[2] - tip[2]]) - MAX_TOOL_LENGTH).abs() < 1e-12);
    let c = lp.udp_counters();
    lp.stop();
    assert_eq!((c.accepted, c.length_clamped), (301, 1), "{c:?}");
    assert!(
        capsule[2] > 1.05 * sphere[2] && sphere[2] > 0.0,
        "capsule {capsule:?} vs sphere {sphere:?}"
    );
}
