//! The patched model in the loop, on the three-patch T4ANP block of the patched runtime's tests
//! (centres at x = 0.01 | 0.02 | 0.03 m on the top face, spacing 0.01 m, hysteresis 0.25: the
//! switches lie at x = 0.01625 and 0.02625 m). The slide steps the loop's own step function at a
//! fixed 1 ms (deterministic: no thread, no clock); the other tests run the thread and poll for
//! steps taken after the probe was set.

use std::sync::Arc;
use std::time::{Duration, Instant};

use super::*;
use crate::realtime::switch_blend::SWITCH_BLEND_TIME;
use crate::rom::patched_fixture::{fixture, H};
use crate::rom::{CheckLoads, PatchedRuntime};

const RADIUS: f64 = 0.005;

fn press(x: f64, depth: f64) -> [f64; 3] {
    [x, 0.01, H + RADIUS - depth]
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    contact::distance(a, b)
}

fn norm(a: [f64; 3]) -> f64 {
    dist(a, [0.0; 3])
}

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn params(rate_hz: f64) -> LoopParams {
    LoopParams {
        rate_hz,
        probe_radius: RADIUS,
        log_overruns: false,
        realtime_priority: false,
        ..Default::default()
    }
}

/// Polls `f` every millisecond until it holds (panics after 20 s).
fn until(what: &str, mut f: impl FnMut() -> bool) {
    let t0 = Instant::now();
    while !f() {
        assert!(t0.elapsed() < Duration::from_secs(20), "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(1));
    }
}

/// A slide at 2 cm/s (0.02 mm per 1 ms step) across both patch boundaries at a fixed 1.5 mm
/// depth, from x = 12 to 28 mm: the model's force steps at the second switch by more than the
/// bound (1.6 % of max |F|; the first switch is nearly seamless on this block), more than any
/// ordinary step of the slide (the largest, 1.2 %, where the probe passes over the top nodes at
/// x = 20 mm); the force sent to devices never steps by more than the bound, keeps the force sent
/// before it at each switch, is flagged while it differs, never pulls, and settles on the model's.
#[test]
fn a_slide_across_patch_boundaries_sends_a_continuous_force() {
    let fx = fixture();
    let rt = Arc::new(fx.patched);
    let lp = RealtimeLoop::new(rt.clone(), params(1000.0)).unwrap();
    assert_eq!(lp.runtime().kind(), "patched");
    let (dt, depth, step) = (1e-3, 1.5e-3, 2e-5);
    let (x0, x1): (f64, f64) = (0.012, 0.028);
    // (model force, sent force, switched, blending flag of the force sample)
    let mut rows: Vec<([f64; 3], [f64; 3], bool, bool)> = Vec::new();
    let mut forces = lock(&lp.forces).take().unwrap();
    let (ramp, hold) = (20usize, 300usize);
    {
        let mut worker = lock(&lp.worker);
        let Worker::Idle(core) = &mut *worker else {
            panic!("the loop is not idle")
        };
        let mut last_switches = 0;
        let slide = ((x1 - x0) / step).round() as usize;
        for i in 0..ramp + slide + hold {
            let x = x0 + step * (i.saturating_sub(ramp).min(slide) as f64);
            let d = depth * ((i + 1) as f64 / ramp as f64).min(1.0);
            lp.set_probe(Some(press(x, d))).unwrap();
            core.step(&lp.shared, dt);
            let s = lp.snapshot();
            let f = *forces.read();
            assert_eq!((f.seq, f.force), (s.seq, s.haptic_force));
            assert_eq!(s.patch, LoopModel::patch(&core.state).map(|p| p.0));
            rows.push((
                s.probe_force,
                s.haptic_force,
                s.patch_switches > last_switches,
                f.blending,
            ));
            last_switches = s.patch_switches;
        }
        assert_eq!(last_switches, 2, "two boundaries, two switches");
        assert_eq!(LoopModel::patch(&core.state).map(|p| p.0), Some(2));
    }
    let fmax = rows.iter().map(|r| norm(r.0)).fold(0.0, f64::max);
    assert!(fmax > 0.05, "a press of 1.5 mm: {fmax} N");
    // change of the model's (j = 0) or the sent (j = 1) force over step k
    let change = |k: usize, j: usize| {
        let (a, b) = if j == 0 {
            (rows[k].0, rows[k - 1].0)
        } else {
            (rows[k].1, rows[k - 1].1)
        };
        dist(a, b)
    };
    let switch_steps: Vec<usize> = (0..rows.len()).filter(|&k| rows[k].2).collect();
    let bound = 0.016 * fmax;
    let sliding = ramp + 1..rows.len();
    let model_jump = switch_steps.iter().map(|&k| change(k, 0)).fold(0.0, f64::max);
    let ordinary = sliding
        .clone()
        .filter(|k| !switch_steps.contains(k))
        .map(|k| change(k, 0))
        .fold(0.0, f64::max);
    let sent = sliding.map(|k| change(k, 1)).fold(0.0, f64::max);
    eprintln!(
        "max |F| {fmax:.4} N; largest model step at a switch {:.2} %, elsewhere {:.2} %; sent force steps <= {:.2} %",
        100.0 * model_jump / fmax,
        100.0 * ordinary / fmax,
        100.0 * sent / fmax
    );
    // the slide has the step the blend removes (without it the sent force is the model's)
    assert!(
        model_jump > bound && ordinary < bound,
        "{model_jump} and {ordinary} against {bound}"
    );
    assert!(sent <= bound, "the sent force steps by {sent} N (bound {bound} N)");
    for &k in &switch_steps {
        assert!(rows[k].3, "step {k}: the switch's force is flagged PATCH_BLEND");
        assert!(change(k, 1) < 1e-12, "the switch step sends the force sent before it");
    }
    for (k, r) in rows.iter().enumerate() {
        assert!(
            dot(r.1, r.0) >= 0.0 && norm(r.1) <= contact::MAX_FORCE,
            "step {k}: {r:?}"
        );
    }
    // held after the slide: 300 ms = 10 tau later, the sent force is the model's and unflagged
    let last = rows.last().unwrap();
    assert!(
        10.0 * SWITCH_BLEND_TIME <= 0.3 + 1e-12 && dist(last.1, last.0) < 1e-3 && !last.3,
        "{last:?}"
    );
    let stats = lp.stats();
    assert_eq!(stats.patch_switches, 2);
    assert!(stats.blended_steps >= 2, "{stats:?}");
}

/// The thread steps the patched model: after free steps (round-off, no exact zero) a press at
/// patch 1's centre selects patch 1 as from rest (no switch), pushes back, and the asynchronous error check judges the state of the snapshot's
/// active patch (its reading equals the offline estimate of u = V_1 xi); a reset puts it at rest.
#[test]
fn the_loop_runs_a_patched_model_with_its_error_check() {
    let fx = fixture();
    let model = Arc::new(fx.block.model.clone());
    let rt: Arc<PatchedRuntime> = Arc::new(fx.patched);
    let check = Arc::new(crate::rom::ErrorCheck::new(model, rt.surface_nodes().to_vec()).unwrap());
    let lp = RealtimeLoop::new(
        rt.clone(),
        LoopParams {
            error_check_rate_hz: 50.0,
            // 0.1 mm per 1 ms step: the press ramps in
            max_speed: 0.1,
            ..params(1000.0)
        },
    )
    .unwrap();
    lp.attach_error_check(check.clone(), Some(1e3)).unwrap();
    assert_eq!(lp.error_indicator(), ErrorIndicator::NewtonCheck);
    let target = press(0.02, 1.5e-3);
    // the organ steps free first (as in real use: the tool comes later)
    lp.start().unwrap();
    until("free steps", || lp.snapshot().seq > 5);
    lp.set_probe(Some(press(0.02, -1e-3))).unwrap();
    until("a step above the surface", || lp.snapshot().applied_probe.is_some());
    lp.set_probe(Some(target)).unwrap();
    let s0 = lp.snapshot().seq;
    until("the press applied and checked", || {
        let s = lp.snapshot();
        s.seq > s0
            && s.applied_probe.is_some_and(|p| p.position == target)
            && s.check.reading.is_some_and(|c| c.contact && c.state_seq > s0)
            && !s.check.pending
    });
    // A reading is the check of a state a few steps older than the latest (how many depends on
    // the machine's load, and the held press relaxes in between): keep the snapshots seen while
    // waiting, and compare a reading with the offline check of the very state it checked.
    let (checks0, _) = lp.error_check_counts();
    let mut seen = std::collections::HashMap::new();
    let mut matched = None;
    until("a check of a state seen in a snapshot", || {
        let s = lp.snapshot();
        let reading = s.check.reading.filter(|c| c.contact && c.state_seq > s0);
        seen.insert(s.seq, s.clone());
        if lp.error_check_counts().0 > checks0 {
            if let Some(c) = reading {
                if let Some(at) = seen.get(&c.state_seq) {
                    matched = Some((c, at.clone(), s));
                    return true;
                }
            }
        }
        seen.retain(|&q, _| q + 5000 > s.seq);
        false
    });
    let (reading, at, s) = matched.unwrap();
    lp.stop();
    assert_eq!(s.patch, Some(1));
    assert_eq!(
        s.patch_switches, 0,
        "from rest the first load picks its patch without a switch"
    );
    assert_eq!(s.xi.len(), rt.patch(1).n_modes());
    assert!(s.probe_force[2] > 0.0 && s.contacts > 0, "{:?}", s.probe_force);
    assert_eq!(s.haptic_force, s.probe_force, "no switch: the model's force");
    assert!(reading.relative.is_finite() && !reading.failed, "{reading:?}");
    // the reading is the check of the active patch's state u = V_1 xi at step `state_seq`
    let mut u = vec![0.0; 3 * rt.n_nodes()];
    lp.runtime().displacement_of(at.patch, &at.xi, &mut u).unwrap();
    let loads = CheckLoads {
        probe: at.applied_probe,
        ..Default::default()
    };
    let offline = check.estimate(&u, &loads).unwrap().relative;
    assert!(
        (reading.relative - offline).abs() <= 1e-6 * offline,
        "loop reading {} of step {} against the offline check {offline} of the same state",
        reading.relative,
        reading.state_seq
    );
    assert!(offline > 0.0 && offline.is_finite());
    lp.reset();
    let r = lp.snapshot();
    assert_eq!((r.seq, r.patch_switches, r.haptic_force), (0, 0, [0.0; 3]));
}
