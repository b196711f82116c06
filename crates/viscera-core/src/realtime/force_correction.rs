//! The multirate force correction of the reduced model stepped beside the full one: the device
//! gets the reduced model's force at the haptic rate plus a correction that follows the full
//! model's last force, so it moves toward the full model's answer without jumping when a (slow)
//! full step finishes. This is the multirate scheme of haptic rendering with a fast local model
//! corrected by a slow accurate one (Cavusoglu & Tendick 2000; Astley & Hayward 1998).
//!
//! At each new full-model force f_full the target offset becomes d = f_full - f_red (f_red the
//! reduced force of the same moment); the correction c follows d with the first-order lag
//! dc/dt = (d - c) / [`CORRECTION_TIME`], and the force sent is f_red + w c with the contact
//! weight w = min(1, |f_red| / |f_red at the target|): as the reduced contact releases (f_red -> 0)
//! the correction fades with it, so the device never feels a push the reduced contact does not
//! carry. Every term is continuous in time and in f_red.

/// Time constant of the correction's lag \[s\]: a full step of the default liver takes 0.1-0.3 s, so
/// the correction settles within one full step and changes at most |d - c| dt / 0.05 s per slot.
pub const CORRECTION_TIME: f64 = 0.05;

/// Smallest reduced force magnitude the contact weight divides by [N].
const FORCE_FLOOR: f64 = 1e-3;

/// The correction's state (see the module documentation).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ForceCorrection {
    correction: [f64; 3],
    target: [f64; 3],
    /// |f_red| when the target was set [N].
    reference: f64,
    /// The full-model step the target comes from (0: none yet).
    model_seq: u64,
}

impl ForceCorrection {
    /// Advances the correction by `dt` \[s\] and returns the force to send for the reduced force
    /// `reduced` \[N\]. `model` is the full model's latest (step number, force \[N\], probe in
    /// contact), if any; a new step number sets a new target (zero when that step had no probe).
    pub fn update(&mut self, reduced: [f64; 3], model: Option<(u64, [f64; 3], bool)>, dt: f64) -> [f64; 3] {
        if let Some((seq, force, active)) = model {
            if seq != self.model_seq && seq > 0 {
                self.model_seq = seq;
                self.target = if active {
                    [force[0] - reduced[0], force[1] - reduced[1], force[2] - reduced[2]]
                } else {
                    [0.0; 3]
                };
                self.reference = norm(reduced);
            }
        }
        let a = if dt.is_finite() && dt > 0.0 {
            1.0 - (-dt / CORRECTION_TIME).exp()
        } else {
            0.0
        };
        for k in 0..3 {
            self.correction[k] += a * (self.target[k] - self.correction[k]);
        }
        let w = (norm(reduced) / self.reference.max(FORCE_FLOOR)).min(1.0);
        [
            reduced[0] + w * self.correction[0],
            reduced[1] + w * self.correction[1],
            reduced[2] + w * self.correction[2],
        ]
    }

    /// The current correction c \[N\] (before the contact weight).
    pub fn correction(&self) -> [f64; 3] {
        self.correction
    }

    /// Forgets the correction (the loop was reset).
    pub fn reset(&mut self) {
        *self = Self::default();
    }
}

fn norm(v: [f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
        norm([a[0] - b[0], a[1] - b[1], a[2] - b[2]])
    }

    /// Held pose, the reduced model 40 % soft: the sent force moves to the full model's force
    /// within a few time constants, every slot's change is at most |d| dt / tau (no jump when a
    /// full step lands), and a second full step with the same answer changes nothing.
    #[test]
    fn sent_force_follows_the_full_model_without_jumps() {
        let (reduced, full) = ([0.0, 0.0, 0.6], [0.0, 0.0, 1.0]);
        let dt = 1e-3;
        let mut c = ForceCorrection::default();
        let mut last = c.update(reduced, None, dt);
        assert_eq!(last, reduced, "no full force yet: the reduced force");
        let bound = dist(full, reduced) * dt / CORRECTION_TIME * (1.0 + 1e-12);
        for slot in 0..500 {
            // a full step lands every 200 slots (a 0.2 s full step)
            let model = Some((1 + slot / 200, full, true));
            let f = c.update(reduced, model, dt);
            assert!(dist(f, last) <= bound, "slot {slot}: {f:?} after {last:?}");
            last = f;
        }
        assert!(dist(last, full) < 1e-3 * norm(full), "{last:?}");
    }

    /// The reduced contact releases: the corrected force fades with the reduced force (zero when
    /// it is zero), continuously.
    #[test]
    fn correction_fades_with_the_reduced_contact() {
        let dt = 1e-3;
        let mut c = ForceCorrection::default();
        for _ in 0..400 {
            c.update([0.0, 0.0, 0.5], Some((1, [0.0, 0.0, 1.0], true)), dt);
        }
        let mut last = c.update([0.0, 0.0, 0.5], Some((1, [0.0, 0.0, 1.0], true)), dt);
        for i in (0..=100).rev() {
            let fr = [0.0, 0.0, 0.5 * i as f64 / 100.0];
            let f = c.update(fr, Some((1, [0.0, 0.0, 1.0], true)), dt);
            assert!(dist(f, last) <= 0.011 + 1e-12, "{f:?} after {last:?}");
            assert!(f[2] >= fr[2] - 1e-12, "still pushes out");
            last = f;
        }
        assert_eq!(last, [0.0; 3], "no reduced contact: no force");
    }
}
