//! A continuous force across a patch switch of the patched model ([`crate::rom::PatchedRuntime`]).
//!
//! Two patches' models disagree away from their centres (on the default liver the force changes
//! by about a third at a switch), so the force of the step that switches is not the force of the
//! step before it: sent as is, a haptic device would feel a step. At a switch the blend keeps the
//! jump d = F_new - F_sent (the new patch's force against the force last sent) and sends
//!
//!   F_sent(t) = F_new(t) - w(t) d exp(-(t - t_s) / [`SWITCH_BLEND_TIME`]),
//!
//! with the contact weight w = min(1, |F_new(t)| / |F_new(t_s)|): the step of the switch sends
//! exactly the force sent before it, then the sent force moves to the new patch's model with the
//! time constant tau, changing per step by at most the model's own change plus |d| dt / tau. The
//! weight fades the offset with the contact (as the correction of `force_correction` does): when
//! the tool lifts the offset goes with it, so the blend never sends a force without contact.
//! Two guards hold the sent force to what the model may send: its component against the model's
//! force direction (a pull of the tool into the organ) is removed, and its magnitude is bounded by
//! the runtime's force bound [`MAX_FORCE`] (direction kept). A switch during a blend starts from
//! the force last sent, so a chain of switches is continuous too.

use crate::contact::{bound_force, MAX_FORCE};

/// Time constant tau of the blend \[s\]: 30 ms, within the 20-50 ms that a hand does not resolve
/// as a step at haptic rates, and short against the time a slide across a patch takes (a patch
/// spacing of 12 mm at 10 cm/s is 120 ms), so the device follows the new patch's model within a
/// few time constants.
pub const SWITCH_BLEND_TIME: f64 = 0.03;

/// Below this difference between the sent force and the model's \[N\] the blend is over (its flag
/// clears): 1 mN, below what a haptic device renders.
pub const BLEND_FLAG_FLOOR: f64 = 1e-3;

/// Smallest force magnitude the contact weight divides by \[N\].
const FORCE_FLOOR: f64 = 1e-6;

/// The blend's state (see the module documentation).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct SwitchBlend {
    /// The decaying jump d exp(-(t - t_s) / tau) \[N\].
    offset: [f64; 3],
    /// |F_new| at the switch \[N\].
    reference: f64,
    /// The force sent last \[N\] (None: nothing sent since the last reset).
    last: Option<[f64; 3]>,
}

/// What [`SwitchBlend::update`] returns.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct BlendedForce {
    /// The force to send \[N\].
    pub force: [f64; 3],
    /// The sent force differs from the model's by more than [`BLEND_FLAG_FLOOR`] (a switch
    /// lately): datagram flag PATCH_BLEND.
    pub blending: bool,
    /// The blended force was scaled down to [`MAX_FORCE`].
    pub limited: bool,
}

impl SwitchBlend {
    /// The force to send for the model's force `model` \[N\] of a step of `dt` \[s\]; `switched`:
    /// the step began with a switch of the active patch.
    pub fn update(&mut self, model: [f64; 3], switched: bool, dt: f64) -> BlendedForce {
        if switched {
            if let Some(last) = self.last {
                self.offset = sub(model, last);
                self.reference = norm(model);
            }
        } else if dt.is_finite() && dt > 0.0 {
            let decay = (-dt / SWITCH_BLEND_TIME).exp();
            self.offset = self.offset.map(|v| v * decay);
        }
        let m = norm(model);
        let w = if self.reference > FORCE_FLOOR {
            (m / self.reference).min(1.0)
        } else {
            0.0
        };
        let mut force = sub(model, self.offset.map(|v| w * v));
        // never a pull into the organ: no component against the model's own force
        if m > 0.0 {
            let along = dot(force, model) / m;
            if along < 0.0 {
                force = sub(force, model.map(|v| v * along / m));
            }
        } else {
            force = [0.0; 3];
        }
        let (force, limited) = bound_force(force, MAX_FORCE);
        self.last = Some(force);
        BlendedForce {
            force,
            blending: norm(sub(force, model)) > BLEND_FLAG_FLOOR,
            limited,
        }
    }

    /// The current offset d exp(-(t - t_s) / tau) \[N\] (before the contact weight).
    pub fn offset(&self) -> [f64; 3] {
        self.offset
    }

    /// Forgets the blend (the loop was reset).
    pub fn reset(&mut self) {
        *self = Self::default();
    }
}

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn norm(v: [f64; 3]) -> f64 {
    dot(v, v).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
        norm(sub(a, b))
    }

    /// A held press across a switch whose model force jumps by 40 %: the step of the switch sends
    /// the force sent before it, every later step changes by at most |d| dt / tau, and the sent
    /// force reaches the new model's within a few time constants (the flag then clears).
    #[test]
    fn a_switch_jump_becomes_a_continuous_approach() {
        let (old, new) = ([0.0, 0.1, 1.0], [0.0, 0.0, 1.4]);
        let dt = 1e-3;
        let mut b = SwitchBlend::default();
        for _ in 0..10 {
            assert_eq!(b.update(old, false, dt).force, old, "no switch: the model's force");
        }
        let at = b.update(new, true, dt);
        assert!(dist(at.force, old) < 1e-15 && at.blending, "{at:?}");
        let bound = dist(new, old) * dt / SWITCH_BLEND_TIME * (1.0 + 1e-12);
        let mut last = at.force;
        for k in 0..400 {
            let f = b.update(new, false, dt);
            assert!(dist(f.force, last) <= bound, "step {k}: {f:?} after {last:?}");
            last = f.force;
        }
        assert!(dist(last, new) < 1e-4 && !b.update(new, false, dt).blending);
    }

    /// The tool lifts during a blend whose old force was the larger: the offset fades with the
    /// contact (no force without contact), never turns into a pull, and a second switch during
    /// the blend starts from the force last sent.
    #[test]
    fn the_blend_fades_with_the_contact_never_pulls_and_chains() {
        let dt = 1e-3;
        let mut b = SwitchBlend::default();
        b.update([0.0, 0.0, 2.0], false, dt);
        let f = b.update([0.0, 0.0, 1.0], true, dt);
        assert_eq!(f.force, [0.0, 0.0, 2.0]);
        for i in (0..=100).rev() {
            let model = [0.0, 0.0, i as f64 / 100.0];
            let f = b.update(model, false, dt).force;
            assert!(f[2] >= model[2] - 1e-12 && f[2] <= 2.0, "{f:?} for {model:?}");
        }
        assert_eq!(b.update([0.0; 3], false, dt).force, [0.0; 3], "no contact: no force");
        // the new model's force turned against the force sent (a sideways slide): the sent
        // force keeps no component against the model's, at the switch and after it
        let mut b = SwitchBlend::default();
        b.update([0.0, 0.0, 1.0], false, dt);
        let m = [1.0, 0.0, -0.1];
        for k in 0..100 {
            let f = b.update(m, k == 0, dt).force;
            assert!(dot(f, m) >= -1e-15 && norm(f) <= norm(m).max(1.0) + 1e-12, "{k}: {f:?}");
        }
        // a second switch mid-blend: continuous from the last sent force
        b.update([0.0, 0.0, 2.0], true, dt);
        let last = b.update([3.0, 0.0, 0.2], false, dt).force;
        let h = b.update([1.0, 0.0, 0.5], true, dt);
        assert!(dist(h.force, last) < 1e-15, "{h:?} after {last:?}");
    }

    /// A blend toward a force near the bound never sends more than the bound.
    #[test]
    fn the_blended_force_stays_within_the_force_bound() {
        let dt = 1e-3;
        let mut b = SwitchBlend::default();
        b.update([0.0, 0.0, MAX_FORCE], false, dt);
        b.update([0.0, 0.0, 0.5 * MAX_FORCE], true, dt);
        for _ in 0..50 {
            let f = b.update([0.0, 0.0, MAX_FORCE], false, dt);
            assert!(norm(f.force) <= MAX_FORCE, "{f:?}");
        }
    }
}
