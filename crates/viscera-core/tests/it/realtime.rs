//! The reduced runtime on a box-derived model, the real-time loop and the haptic UDP server.

use std::net::UdpSocket;
use std::sync::Arc;
use std::time::{Duration, Instant};

use viscera_core::material::CompressibleNeoHookean;
use viscera_core::mesh::TetMesh;
use viscera_core::realtime::haptics::{self, PoseMessage, POSE_ACTIVE};
use viscera_core::realtime::{ForceSource, LoopParams, RealtimeLoop};
use viscera_core::rom::{Probe, ReducedModelData, ReducedRuntime};
use viscera_core::Model;

use crate::common::{boundary_nodes, nodes_at, response_basis};

const L: f64 = 0.04;

/// A 4 cm box (4^3 cells) of a soft compressible solid fixed at its base, reduced to the span of
/// its linear static responses to unit forces at nine top nodes around the centre (three directions each), with
/// creep terms (0.5, 0.5 s), (0.2, 5 s) on every surface node.
fn box_runtime() -> ReducedRuntime {
    box_model_and_runtime(true).1
}

/// The box's full model and its reduced runtime (creep terms on every surface node if `creep`,
/// else a purely elastic reduced model).
fn box_model_and_runtime(creep: bool) -> (Arc<Model>, ReducedRuntime) {
    let mesh = TetMesh::box_grid([4, 4, 4], [L, L, L]).unwrap();
    let fixed = nodes_at(&mesh, 2, 0.0);
    let top = nodes_at(&mesh, 2, L);
    let points = mesh.points().to_vec();
    let (surface, faces) = boundary_nodes(&mesh);
    let material = Arc::new(CompressibleNeoHookean::from_young_poisson(5000.0, 0.3).unwrap());
    let model = Model::builder(mesh, material).fix(fixed.clone()).build().unwrap();
    // The top-centre node (2, 2, 4), its four neighbours and four others on the top face.
    let node = |i: usize, j: usize| {
        top.iter()
            .copied()
            .find(|&a| {
                (points[a][0] - i as f64 * L / 4.0).abs() < 1e-9 && (points[a][1] - j as f64 * L / 4.0).abs() < 1e-9
            })
            .unwrap()
    };
    let loaded: Vec<usize> = [(2, 2), (1, 2), (3, 2), (2, 1), (2, 3), (1, 1), (3, 3), (1, 3), (3, 1)]
        .iter()
        .map(|&(i, j)| node(i, j))
        .collect();
    let r = 8;
    let (basis, stiffness) = response_basis(&model, &fixed, &loaded, r);
    let s = surface.len();
    let a = if creep { [0.5, 0.2] } else { [0.0, 0.0] };
    let runtime = ReducedRuntime::new(ReducedModelData {
        basis,
        n_modes: r,
        stiffness,
        points,
        surface_nodes: surface,
        surface_triangles: faces,
        creep_terms: (0..s).flat_map(|_| [a[0], 0.5, a[1], 5.0]).collect(),
        n_creep_terms: 2,
        fixed,
    })
    .unwrap();
    (Arc::new(model), runtime)
}

/// A 6 mm probe above the centre of the top face, its lowest point `depth` below the surface.
fn probe_at(rt: &ReducedRuntime, depth: f64) -> Probe {
    let radius = 0.006;
    Probe {
        position: [L / 2.0, L / 2.0, L + radius - depth],
        radius,
        stiffness: rt.default_contact_stiffness(),
        tail: None,
    }
}

#[test]
fn probe_force_on_the_box_opposes_the_push_and_grows_with_depth() {
    let rt = box_runtime();
    let mut last = 0.0;
    for depth in [0.5e-3, 1e-3, 2e-3, 3e-3] {
        let mut st = rt.new_state();
        let out = rt.step(&mut st, Some(&probe_at(&rt, depth)), 1e-3).unwrap();
        assert!(out.converged, "depth {depth}: {out:?}");
        assert!(out.contacts >= 1);
        let f = out.probe_force;
        assert!(f[2] > last, "depth {depth}: upward force {} after {last}", f[2]);
        // The grid's triangles split each square along one diagonal, so the dimple (and the
        // contact consistent with it) is symmetric about that diagonal only: f_x = f_y, small.
        assert!((f[0] - f[1]).abs() < 1e-6 * f[2], "{f:?}");
        assert!(f[0].abs() < 0.02 * f[2] && f[1].abs() < 0.02 * f[2], "{f:?}");
        last = f[2];
    }
}

#[test]
fn held_probe_on_the_box_creeps_and_the_force_relaxes() {
    let rt = box_runtime();
    // A probe wide enough to touch the centre node and its four neighbours (1 cm away), so it
    // cannot slip between nodes of this coarse mesh.
    let radius = 0.02;
    let probe = Probe {
        position: [L / 2.0, L / 2.0, L + radius - 3e-3],
        radius,
        stiffness: rt.default_contact_stiffness(),
        tail: None,
    };
    let mut st = rt.new_state();
    let first = rt.step(&mut st, Some(&probe), 1e-3).unwrap().probe_force[2];
    // The top-centre node, right under the probe.
    let x0 = rt.reference_surface();
    let c = (0..rt.n_surface())
        .min_by(|&a, &b| {
            let d = |i: usize| {
                (x0[3 * i] - L / 2.0).powi(2) + (x0[3 * i + 1] - L / 2.0).powi(2) + (x0[3 * i + 2] - L).powi(2)
            };
            d(a).total_cmp(&d(b))
        })
        .unwrap();
    let mut x = vec![0.0; 3 * rt.n_surface()];
    rt.surface_positions(&st, &mut x).unwrap();
    let z0 = x[3 * c + 2];
    for _ in 0..1999 {
        rt.step(&mut st, Some(&probe), 1e-3).unwrap();
    }
    let later = rt.step(&mut st, Some(&probe), 1e-3).unwrap().probe_force[2];
    rt.surface_positions(&st, &mut x).unwrap();
    let z1 = x[3 * c + 2];
    assert!(later < 0.9 * first, "force {first} -> {later}");
    assert!(later > 0.0);
    assert!(
        z1 < z0,
        "the surface sinks further while the probe is held ({z0} -> {z1})"
    );
}

#[test]
fn loop_publishes_forces_and_resets() {
    let rt = Arc::new(box_runtime());
    let params = LoopParams {
        log_overruns: false,
        ..Default::default()
    };
    let lp = RealtimeLoop::new(rt.clone(), params).unwrap();
    lp.start().unwrap();
    lp.set_probe(Some(probe_at(&rt, 2e-3).position)).unwrap();
    std::thread::sleep(Duration::from_millis(600));
    let snap = lp.snapshot();
    let stats = lp.stats();
    lp.stop();
    eprintln!("{stats:?}");
    assert!(!lp.is_running());
    // The rate itself depends on the machine and its load: benchmarks/realtime_rate.py measures it.
    assert!(stats.steps > 0 && stats.step_median_s > 0.0, "{stats:?}");
    assert!(snap.probe_force[2] > 0.0 && snap.contacts > 0, "{snap:?}");
    // Simulated time follows the wall clock (skipped slots included).
    assert!((snap.time - snap.seq as f64 * 1e-3) > -1e-9);
    // Stopped, reset: back at rest.
    lp.reset();
    let s = lp.snapshot();
    assert_eq!((s.seq, s.time), (0, 0.0));
    assert_eq!(lp.stats().steps, 0);
}

#[test]
fn haptic_server_answers_every_pose_and_counts_garbage() {
    let rt = Arc::new(box_runtime());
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
    let position = probe_at(&rt, 2e-3).position;
    let t0 = Instant::now();
    let mut buf = [0u8; 256];
    let mut last_force = [0.0; 3];
    for seq in 1..=200u32 {
        let pose = PoseMessage {
            flags: POSE_ACTIVE,
            seq,
            client_time_ns: t0.elapsed().as_nanos() as u64,
            position,
            orientation: [1.0, 0.0, 0.0, 0.0],
            radius: 0.0,
            version: 1,
            tail: [0.0; 3],
        };
        client.send_to(&haptics::encode_pose(&pose), addr).unwrap();
        let (len, _) = client.recv_from(&mut buf).expect("a force for every pose");
        let f = haptics::decode_force(&buf[..len]).unwrap();
        assert_eq!((f.seq, f.client_time_ns), (seq, pose.client_time_ns));
        last_force = f.force;
        std::thread::sleep(Duration::from_millis(1));
    }
    assert!(last_force[2] > 0.0, "{last_force:?}");
    // Garbage, a replay and an old sequence number: no answers, each counted.
    let good = haptics::encode_pose(&PoseMessage {
        flags: POSE_ACTIVE,
        seq: 150,
        client_time_ns: 0,
        position,
        orientation: [1.0, 0.0, 0.0, 0.0],
        radius: 0.0,
        version: 1,
        tail: [0.0; 3],
    });
    client.send_to(b"hello", addr).unwrap();
    client.send_to(&[0u8; 1500], addr).unwrap();
    let mut wrong_magic = good.clone();
    wrong_magic[0] = b'Z';
    client.send_to(&wrong_magic, addr).unwrap();
    client.send_to(&good, addr).unwrap();
    client.set_read_timeout(Some(Duration::from_millis(200))).unwrap();
    assert!(client.recv_from(&mut buf).is_err(), "no reply to dropped datagrams");
    let c = lp.udp_counters();
    lp.stop();
    assert_eq!(c.accepted, 200);
    assert_eq!(c.replied, 200);
    assert_eq!(
        (c.too_short, c.oversized, c.bad_magic, c.out_of_order),
        (1, 1, 1, 1),
        "{c:?}"
    );
    assert_eq!(c.received, 204);
}

/// Sends one active (or lifted) pose and returns the decoded force reply.
fn exchange(
    client: &UdpSocket,
    addr: std::net::SocketAddr,
    seq: u32,
    position: [f64; 3],
    active: bool,
) -> haptics::ForceMessage {
    let pose = PoseMessage {
        flags: if active { POSE_ACTIVE } else { 0 },
        seq,
        client_time_ns: 0,
        position,
        orientation: [1.0, 0.0, 0.0, 0.0],
        radius: 0.0,
        version: 1,
        tail: [0.0; 3],
    };
    client.send_to(&haptics::encode_pose(&pose), addr).unwrap();
    let mut buf = [0u8; 256];
    let (len, _) = client.recv_from(&mut buf).expect("a force for every pose");
    haptics::decode_force(&buf[..len]).unwrap()
}

/// Sends poses every 2 ms until `done` holds for a reply (a hang guard of 120 s, not a speed
/// requirement) and returns that reply.
fn until(
    client: &UdpSocket,
    addr: std::net::SocketAddr,
    seq: &mut u32,
    position: [f64; 3],
    active: bool,
    done: impl Fn(&haptics::ForceMessage) -> bool,
) -> haptics::ForceMessage {
    let t0 = Instant::now();
    loop {
        *seq += 1;
        let f = exchange(client, addr, *seq, position, active);
        if done(&f) {
            return f;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(120),
            "condition never met; last reply {f:?}"
        );
        std::thread::sleep(Duration::from_millis(2));
    }
}

/// The error check beside the loop, end to end over UDP: a deep press near the box's edge (far
/// outside the training forces) sets MODEL_UNCERTAIN once the companion has checked it, with the
/// estimate an offline check of the same state gives; lifting the probe clears it; the
/// companion never makes the loop miss a slot.
#[test]
fn error_check_beside_the_loop_flags_a_deep_press_and_clears_on_lift() {
    use viscera_core::rom::{CheckLoads, ErrorCheck};
    let (model, rt) = box_model_and_runtime(false);
    let rt = Arc::new(rt);
    let check = Arc::new(ErrorCheck::new(model.clone(), rt.surface_nodes().to_vec()).unwrap());
    let mut deep = probe_at(&rt, 10e-3);
    deep.position[0] = L / 8.0;
    // Offline: the check of the reduced model's equilibrium under the press, ramped from touching
    // as the loop's speed limit does, then held (elastic model: the hold changes nothing).
    let mut st = rt.new_state();
    for i in 1..=200 {
        let mut q = deep;
        q.position[2] += 0.02 * (1.0 - (i.min(100) as f64) / 100.0);
        rt.step(&mut st, Some(&q), 1e-3).unwrap();
    }
    let mut u = vec![0.0; model.n_dofs()];
    rt.displacement(&st, &mut u).unwrap();
    let loads = CheckLoads {
        probe: Some(deep),
        ..Default::default()
    };
    let offline = check.estimate(&u, &loads).unwrap().relative;
    assert!(
        offline > 0.05,
        "the untrained press is judged inaccurate offline: {offline}"
    );
    let threshold = 0.5 * offline;
    let lp = RealtimeLoop::new(
        rt.clone(),
        LoopParams {
            rate_hz: 100.0,
            log_overruns: false,
            error_check_rate_hz: 50.0,
            // 0.2 mm per 10 ms step, the offline ramp's rate (the default 1 m/s would set the
            // press 10 mm deep in one step: a different, set-at-once equilibrium)
            max_speed: 0.02,
            ..Default::default()
        },
    )
    .unwrap();
    lp.attach_error_check(check.clone(), Some(threshold)).unwrap();
    assert!(
        lp.attach_error_check(check.clone(), None).is_err(),
        "one check per loop"
    );
    let addr = lp.start_udp("127.0.0.1:0").unwrap();
    lp.start().unwrap();
    let client = UdpSocket::bind("127.0.0.1:0").unwrap();
    client.set_read_timeout(Some(Duration::from_millis(2000))).unwrap();
    let mut seq = 0;
    // At rest: checked states without contact, nothing flagged.
    let f = until(&client, addr, &mut seq, [L / 2.0, L / 2.0, 2.0 * L], false, |_| {
        lp.error_check_counts().0 > 0
    });
    assert_eq!(
        f.flags & (haptics::FORCE_MODEL_UNCERTAIN | haptics::FORCE_UNCHECKED),
        0,
        "{f:?}"
    );
    let skipped0 = lp.stats().skipped_slots;
    // Deep press from just above the surface (the speed limit ramps it): uncertain once a state
    // of this contact is checked.
    let mut above = deep.position;
    above[2] = L + deep.radius + 1e-3;
    until(&client, addr, &mut seq, above, true, |f| {
        f.flags & haptics::FORCE_PROBE_ACTIVE != 0
    });
    until(&client, addr, &mut seq, deep.position, true, |f| {
        f.flags & haptics::FORCE_CONTACT != 0
            && f.flags & haptics::FORCE_MODEL_UNCERTAIN != 0
            && f.flags & haptics::FORCE_UNCHECKED == 0
    });
    // Held: the reading of the settled state is the offline estimate of the same equilibrium
    // (first the speed-limited ramp reaches the commanded press).
    until(&client, addr, &mut seq, deep.position, true, |_| {
        lp.snapshot().applied_probe.is_some_and(|p| p.position == deep.position)
    });
    let (checks0, _) = lp.error_check_counts();
    until(&client, addr, &mut seq, deep.position, true, |_| {
        lp.error_check_counts().0 >= checks0 + 5
    });
    let s = lp.snapshot();
    let reading = s.check.reading.unwrap();
    assert!(s.error_flag && reading.contact && !s.check.pending, "{:?}", s.check);
    // the companion's estimate is the offline check of the (settled, elastic) state it refers to
    rt.displacement_of(&s.xi, &mut u).unwrap();
    let loads = CheckLoads {
        probe: s.applied_probe,
        ..Default::default()
    };
    let same = check.estimate(&u, &loads).unwrap().relative;
    assert!(
        reading.relative > threshold && (reading.relative - same).abs() < 0.05 * same,
        "loop reading {} against the offline check of the snapshot's state {same}",
        reading.relative
    );
    assert!(s.check.age_s >= 0.0 && reading.state_seq <= s.seq && reading.threshold == threshold);
    assert_eq!(s.indicator, viscera_core::realtime::ErrorIndicator::NewtonCheck);
    assert!(s.xi.iter().any(|&v| v != 0.0) && s.applied_probe.is_some());
    // Lift: cleared by a reading of a state without contact.
    let f = until(&client, addr, &mut seq, deep.position, false, |f| {
        f.flags & haptics::FORCE_MODEL_UNCERTAIN == 0
    });
    assert_eq!(f.flags & haptics::FORCE_CONTACT, 0, "{f:?}");
    assert!(!lp.snapshot().check.reading.unwrap().contact);
    let stats = lp.stats();
    let (checks, failures) = lp.error_check_counts();
    lp.stop();
    eprintln!("offline {offline}; {stats:?}; {checks} checks, {failures} failed");
    // The loop never waited for the check: no slot was missed while the checks ran (a 10 ms
    // period against reduced steps of tens of microseconds), and it stepped several times per check.
    assert_eq!(stats.skipped_slots, skipped0, "{stats:?}");
    assert!(stats.steps > checks, "{stats:?}: {checks} checks");
}

/// The full model in the loop with the reduced model beside it: while a full step is busy (the
/// test hook pauses the full loop) every reply carries the reduced model's (corrected) force,
/// flagged FALLBACK | FROM_REDUCED; without the reduced model the last full force is HELD.
/// Counts only.
#[test]
fn full_model_busy_sends_the_reduced_force_or_holds() {
    use viscera_core::rom::{FullRuntime, FullRuntimeParams};
    let (model, rt) = box_model_and_runtime(true);
    let rt = Arc::new(rt);
    let full = Arc::new(FullRuntime::new(model, rt.surface_nodes().to_vec(), FullRuntimeParams::default()).unwrap());
    let position = probe_at(&rt, 2e-3).position;
    for with_reduced in [true, false] {
        let lp = RealtimeLoop::new(
            full.clone(),
            LoopParams {
                rate_hz: 0.0,
                log_overruns: false,
                ..Default::default()
            },
        )
        .unwrap();
        if with_reduced {
            lp.attach_fallback(rt.clone(), 1000.0).unwrap();
        }
        let addr = lp.start_udp("127.0.0.1:0").unwrap();
        assert!(lp.attach_fallback(rt.clone(), 1000.0).is_err(), "after start_udp");
        lp.start().unwrap();
        let client = UdpSocket::bind("127.0.0.1:0").unwrap();
        client.set_read_timeout(Some(Duration::from_millis(5000))).unwrap();
        let mut seq = 0;
        // pressed, a full step finished with the contact
        until(&client, addr, &mut seq, position, true, |_| lp.snapshot().contacts > 0);
        lp.pause_steps_for_test(true);
        // the step under way finishes; then the full force ages beyond HELD_AFTER
        loop {
            let before = lp.snapshot().seq;
            std::thread::sleep(Duration::from_millis(20));
            if lp.snapshot().seq == before {
                break;
            }
        }
        let (mut reduced, mut held, mut other) = (0, 0, 0);
        let mut forces = Vec::new();
        for _ in 0..50 {
            seq += 1;
            let f = exchange(&client, addr, seq, position, true);
            let from_reduced = f.flags & haptics::FORCE_FROM_REDUCED != 0;
            if from_reduced && f.flags & haptics::FORCE_FALLBACK != 0 {
                reduced += 1;
                forces.push(f.force);
            } else if f.flags & haptics::FORCE_HELD != 0 && !from_reduced {
                held += 1;
            } else {
                other += 1;
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        let snap = lp.snapshot();
        lp.pause_steps_for_test(false);
        // resumed: a fresh full force again
        until(&client, addr, &mut seq, position, true, |f| {
            f.flags & (haptics::FORCE_HELD | haptics::FORCE_FALLBACK) == 0
        });
        lp.stop();
        eprintln!("with_reduced {with_reduced}: reduced {reduced}, held {held}, other {other}");
        assert_eq!(
            other, 0,
            "a busy full step is either covered by the reduced force or held"
        );
        if with_reduced {
            // the reduced thread may itself be late on a loaded machine: then the force is held
            assert!(reduced > 0, "reduced {reduced}, held {held}");
            assert!(
                forces.iter().all(|f| f[2] > 0.0),
                "the reduced force pushes the probe out: {forces:?}"
            );
            assert!(
                matches!(snap.force_source, ForceSource::Reduced | ForceSource::Held),
                "{:?}",
                snap.force_source
            );
        } else {
            assert_eq!((reduced, held), (0, 50));
            assert_eq!(snap.force_source, ForceSource::Held);
        }
    }
}
