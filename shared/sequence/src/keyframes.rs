//! Keyframes: which frames of a traversal become places of the map. A frame is stored only when
//! it differs enough from the last stored place; a robot that stands still (or a camera that
//! repeats its frame) adds nothing, while a moving camera stores every frame. "Enough" is
//! derived from the map's own spacing: a frame is a new place when its distance to the last
//! stored place is at least [`RATIO`] times the median distance between consecutive stored
//! places of the recent past (docs/algorithms/keyframes.md).
//!
//! The rule's state is a function of the stored places alone (the last one's descriptor and the
//! steps between the last [`HISTORY`] + 1), so a restarted mapper rebuilds it exactly from the
//! map file ([`Keyframes::stored`] over the session's last places), and a frame that was not
//! stored, sent again, is decided again the same way.

use std::collections::VecDeque;

/// A frame is a new place when its distance to the last stored place is at least this fraction
/// of the recent steps between stored places (their median).
pub const RATIO: f64 = 0.25;
/// Steps between consecutive stored places whose median is the spacing scale.
pub const HISTORY: usize = 50;
/// Fewest steps before the spacing scale is the data's own; before that, [`PRIOR_STEP`].
pub const MIN_STEPS: usize = 5;
/// The spacing assumed before [`MIN_STEPS`] steps are known: below the smallest median step
/// between consecutive frames of the shipped sequences (0.48, Corridor, SqueezeNet pool5;
/// 0.48-0.89 over their models and layers), for L2-normalised descriptors.
pub const PRIOR_STEP: f64 = 0.4;

/// Which frames become places.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum KeyframeRule {
    /// Every frame is stored.
    Off,
    /// A frame is stored when its distance to the last stored place is at least [`RATIO`] times
    /// the median of the recent steps between stored places ([`PRIOR_STEP`] until
    /// [`MIN_STEPS`] are known).
    Auto,
    /// A frame is stored when its distance to the last stored place is at least this.
    Distance(f64),
}

/// Errors of [`KeyframeRule::validated`].
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("keyframe distance {0}: must be a finite distance > 0")]
pub struct KeyframeError(pub f64);

impl KeyframeRule {
    /// The rule, refusing a fixed distance that is not finite and positive.
    pub fn validated(self) -> Result<Self, KeyframeError> {
        match self {
            KeyframeRule::Distance(d) if !(d.is_finite() && d > 0.0) => Err(KeyframeError(d)),
            r => Ok(r),
        }
    }
}

/// The decision for one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Verdict {
    /// Whether the frame becomes a place.
    pub store: bool,
    /// Its distance to the last stored place (`None`: no place yet, or the rule is off).
    pub distance: Option<f64>,
    /// The distance it had to reach (`None`: the rule is off, or no place yet).
    pub threshold: Option<f64>,
}

/// The keyframe rule's running state over one traversal.
#[derive(Debug, Clone)]
pub struct Keyframes {
    rule: KeyframeRule,
    last: Vec<f32>,
    steps: VecDeque<f64>,
    sorted: Vec<f64>,
}

/// Euclidean distance, summed in f64 (the same for a frame decided live and decided again).
pub fn distance(a: &[f32], b: &[f32]) -> f64 {
    a.iter().zip(b).map(|(&x, &y)| (f64::from(x) - f64::from(y)).powi(2)).sum::<f64>().sqrt()
}

impl Keyframes {
    /// A rule that has seen no place.
    pub fn new(rule: KeyframeRule) -> Self {
        Self { rule, last: Vec::new(), steps: VecDeque::new(), sorted: Vec::new() }
    }

    /// The rule.
    pub fn rule(&self) -> KeyframeRule {
        self.rule
    }

    /// Forgets every place (a new traversal: its first frame is stored).
    pub fn reset(&mut self) {
        self.last.clear();
        self.steps.clear();
    }

    /// The distance a frame must reach from the last stored place to be stored now (`None`:
    /// every frame is stored).
    pub fn threshold(&mut self) -> Option<f64> {
        match self.rule {
            KeyframeRule::Off => None,
            KeyframeRule::Distance(d) => Some(d),
            KeyframeRule::Auto if self.steps.len() < MIN_STEPS => Some(RATIO * PRIOR_STEP),
            KeyframeRule::Auto => {
                self.sorted.clear();
                self.sorted.extend(self.steps.iter().copied());
                let mid = self.sorted.len() / 2;
                let (_, m, _) = self.sorted.select_nth_unstable_by(mid, |a, b| a.total_cmp(b));
                Some(RATIO * *m)
            }
        }
    }

    /// Whether `descriptor` becomes a place; changes nothing (call [`Keyframes::stored`] with
    /// the stored values once it is stored). A descriptor of another length than the last
    /// place's is stored.
    pub fn decide(&mut self, descriptor: &[f32]) -> Verdict {
        let keep = Verdict { store: true, distance: None, threshold: None };
        if self.last.is_empty() || self.last.len() != descriptor.len() {
            return keep;
        }
        let Some(t) = self.threshold() else { return keep };
        let d = distance(&self.last, descriptor);
        Verdict { store: d >= t, distance: Some(d), threshold: Some(t) }
    }

    /// Takes in a stored place (the values as the map holds them): it becomes the last place,
    /// and its step from the one before joins the spacing history.
    pub fn stored(&mut self, descriptor: &[f32]) {
        if !self.last.is_empty() && self.last.len() == descriptor.len() {
            if self.steps.len() == HISTORY {
                self.steps.pop_front();
            }
            self.steps.push_back(distance(&self.last, descriptor));
        }
        self.last.clear();
        self.last.extend_from_slice(descriptor);
    }

    /// Places to replay through [`Keyframes::stored`] to rebuild the state exactly: the last
    /// place and the [`HISTORY`] steps before it.
    pub const REPLAY: usize = HISTORY + 1;
}

/// The frames of a traversal that `rule` stores, in order (indices into `descriptors`).
pub fn select<'a>(
    rule: KeyframeRule,
    descriptors: impl IntoIterator<Item = &'a [f32]>,
) -> Vec<usize> {
    let mut k = Keyframes::new(rule);
    let mut kept = Vec::new();
    for (i, d) in descriptors.into_iter().enumerate() {
        if k.decide(d).store {
            k.stored(d);
            kept.push(i);
        }
    }
    kept
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn unit(v: Vec<f32>) -> Vec<f32> {
        let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
        v.into_iter().map(|x| x / n).collect()
    }

    /// A random walk on the unit sphere: each frame `step` away from the one before (about),
    /// seen with sensor noise of `noise` (distance between two looks at one place, about).
    fn walk(frames: usize, dim: usize, step: f32, noise: f32, seed: u64) -> Vec<Vec<f32>> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut gauss = move |s: f32| -> Vec<f32> {
            (0..dim)
                .map(|_| {
                    let (u, v): (f32, f32) = (rng.random_range(1e-7..1.0), rng.random());
                    s * (-2.0 * u.ln()).sqrt() * (std::f32::consts::TAU * v).cos()
                })
                .collect()
        };
        let per = |d: f32| d / (dim as f32).sqrt();
        let mut at = unit(gauss(1.0));
        let mut out = Vec::new();
        for _ in 0..frames {
            let look: Vec<f32> =
                at.iter().zip(gauss(per(noise) / 2f32.sqrt())).map(|(a, n)| a + n).collect();
            out.push(unit(look));
            at = unit(at.iter().zip(gauss(per(step))).map(|(a, n)| a + n).collect());
        }
        out
    }

    fn kept(rule: KeyframeRule, frames: &[Vec<f32>]) -> Vec<usize> {
        select(rule, frames.iter().map(Vec::as_slice))
    }

    #[test]
    fn a_still_camera_adds_nothing_after_its_first_place() {
        // from the first frame on, and after a stretch of motion
        let still = walk(200, 512, 0.0, 0.02, 1);
        assert_eq!(kept(KeyframeRule::Auto, &still), vec![0]);
        let moving = walk(60, 512, 0.5, 0.02, 2);
        let mut route = moving.clone();
        route.extend(std::iter::repeat_n(moving[59].clone(), 100));
        route.extend(walk(200, 512, 0.0, 0.05, 3).into_iter().map(|_| moving[59].clone()));
        let k = kept(KeyframeRule::Auto, &route);
        assert_eq!(k, (0..60).collect::<Vec<_>>(), "the stop adds nothing");
        // a noisy stop after motion: each look differs by the noise, far below the spacing
        let mut noisy = moving.clone();
        let stop = walk(150, 512, 0.0, 0.08, 4);
        noisy.extend(stop);
        let k = kept(KeyframeRule::Auto, &noisy);
        assert_eq!(k.len(), 61, "the stop's first look is a new place, the rest not: {k:?}");
    }

    #[test]
    fn a_moving_camera_stores_every_frame() {
        for (step, seed) in [(0.3f32, 5u64), (0.5, 6), (1.0, 7)] {
            let frames = walk(300, 512, step, 0.02, seed);
            assert_eq!(kept(KeyframeRule::Auto, &frames).len(), 300, "step {step}");
        }
        // speed changes: a slower stretch is still motion once the scale is learned from it
        let mut frames = walk(100, 512, 0.6, 0.02, 8);
        frames.extend(walk(100, 512, 0.3, 0.02, 9));
        assert_eq!(kept(KeyframeRule::Auto, &frames).len(), 200);
        assert_eq!(kept(KeyframeRule::Off, &walk(50, 64, 0.0, 0.0, 1)).len(), 50);
    }

    #[test]
    fn a_slow_drift_is_stored_once_it_adds_up() {
        // steps of 0.5, then a random crawl of 0.02 per frame: its distance from the last place
        // grows as 0.02 sqrt(k), so it reaches 0.25 x 0.5 after about 40 frames
        let mut frames = walk(40, 512, 0.5, 0.0, 10);
        frames.extend(walk(300, 512, 0.02, 0.0, 11));
        let k = kept(KeyframeRule::Auto, &frames);
        let crawl = k.iter().filter(|&&i| i >= 40).count();
        assert!((5..150).contains(&crawl), "{crawl} of 300 crawling frames stored");
    }

    #[test]
    fn the_spacing_scale_is_sane_from_few_frames() {
        let mut k = Keyframes::new(KeyframeRule::Auto);
        assert_eq!(k.threshold(), Some(RATIO * PRIOR_STEP), "the prior before any place");
        let frames = walk(6, 256, 0.6, 0.0, 12);
        for f in &frames {
            assert!(k.decide(f).store);
            k.stored(f);
        }
        let steps: Vec<f64> = frames.windows(2).map(|w| distance(&w[0], &w[1])).collect();
        let mut s = steps.clone();
        s.sort_by(f64::total_cmp);
        let t = k.threshold().expect("auto");
        assert_eq!(t, RATIO * s[2], "the median of the 5 steps: {steps:?}");
        assert!((0.1..0.2).contains(&t), "{t}");
    }

    #[test]
    fn the_state_is_rebuilt_from_the_stored_places_alone() {
        let mut frames = walk(120, 256, 0.5, 0.02, 13);
        frames.extend(std::iter::repeat_n(frames[119].clone(), 20));
        frames.extend(walk(60, 256, 0.5, 0.02, 14));
        let mut live = Keyframes::new(KeyframeRule::Auto);
        let mut places = Vec::new();
        for f in &frames {
            if live.decide(f).store {
                live.stored(f);
                places.push(f.clone());
            }
        }
        let mut again = Keyframes::new(KeyframeRule::Auto);
        for p in &places[places.len() - Keyframes::REPLAY..] {
            again.stored(p);
        }
        let probe = walk(30, 256, 0.1, 0.02, 15);
        for p in &probe {
            assert_eq!(live.decide(p), again.decide(p));
        }
        assert_eq!(live.threshold(), again.threshold());
    }

    #[test]
    fn a_fixed_distance_and_bad_values() {
        let frames = walk(100, 128, 0.05, 0.0, 16);
        let k = kept(KeyframeRule::Distance(0.2), &frames);
        assert!(k.len() < 40 && k[0] == 0, "{}", k.len());
        for bad in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            assert!(KeyframeRule::Distance(bad).validated().is_err(), "{bad}");
        }
        assert_eq!(KeyframeRule::Distance(0.3).validated(), Ok(KeyframeRule::Distance(0.3)));
        // a descriptor of another length is a new place
        let mut r = Keyframes::new(KeyframeRule::Auto);
        r.stored(&[1.0, 0.0]);
        assert!(r.decide(&[1.0, 0.0, 0.0]).store);
        assert!(!r.decide(&[1.0, 0.0]).store);
    }
}
