//! A brute-force reference of [`crate::SequenceMatcher`], for tests: every line's score is
//! summed explicitly, for every frame it may have begun at, instead of the matcher's running
//! recursion. Integer velocities only (a fractional one is interpolated by the recursion
//! itself); quadratic in the frames: use it on a few frames.

use crate::aliases::Aliases;
use crate::calibrate::{Decision, NullState, PathRow, decide};
use crate::matcher::normalise;
use crate::params::Params;
use crate::pool::Pool;
use crate::segments::Segments;

/// The decisions of `rows` (one distance row per frame), each frame's line scores computed
/// from scratch (the normalisation and the decision, which are not sums along lines, are the
/// matcher's own). Panics on a fractional velocity.
pub fn decisions(params: &Params, rows: &[Vec<f32>]) -> Vec<Decision> {
    decisions_in_segments(params, rows, &[])
}

/// [`decisions`] with the places in segments beginning at `starts`
/// (`SequenceMatcher::set_segments`): a line's places all lie in the segment of its end.
pub fn decisions_in_segments(
    params: &Params,
    rows: &[Vec<f32>],
    starts: &[usize],
) -> Vec<Decision> {
    all_decisions(params, rows, starts, &vec![1; rows.len()])
}

/// [`decisions`] of frames that come `elapsed[t]` frames after the frame before them
/// (`SequenceMatcher::push_elapsed`): the line of velocity v through (t, j) was at place
/// `j − v · (frames elapsed between t − k and t)` at frame t − k. Panics when `elapsed` is
/// not one value per row.
pub fn decisions_elapsed(params: &Params, rows: &[Vec<f32>], elapsed: &[u32]) -> Vec<Decision> {
    assert_eq!(rows.len(), elapsed.len(), "one elapsed count per row");
    all_decisions(params, rows, &[], elapsed)
}

fn all_decisions(
    params: &Params,
    rows: &[Vec<f32>],
    starts: &[usize],
    elapsed: &[u32],
) -> Vec<Decision> {
    // The frames elapsed from the first frame to each.
    let clock: Vec<usize> = elapsed
        .iter()
        .scan(0usize, |t, &e| {
            *t += e as usize;
            Some(*t)
        })
        .collect();
    let segments = Segments::new(starts);
    let velocities: Vec<usize> = params
        .velocities()
        .into_iter()
        .map(|v| {
            assert!(v.fract() == 0.0, "the reference sums integer velocities only, not {v}");
            v as usize
        })
        .collect();
    let mut pool = Pool::default();
    let z: Vec<Vec<f32>> = rows
        .iter()
        .map(|r| {
            let mut out = Vec::new();
            normalise(params, &pool, r, &mut out).add_to(&mut pool, params.decay());
            out
        })
        .collect();
    let mut state = NullState::default();
    let (lambda, short) = (params.decay(), params.support_decay());
    (0..rows.len())
        .map(|t| {
            let n = rows[t].len();
            let mut score = vec![f32::INFINITY; n];
            let mut velocity = vec![0f32; n];
            let mut length = vec![0u32; n];
            let mut recent = vec![0f32; n];
            for &v in &velocities {
                for j in 0..n {
                    // The line's places back from (t, j), while they exist.
                    let mut places = Vec::new();
                    for k in 0..=t {
                        let back = j.checked_sub(v * (clock[t] - clock[t - k]));
                        match back.filter(|&p| p < z[t - k].len() && segments.same(p, j)) {
                            Some(p) => places.push(p),
                            None => break,
                        }
                    }
                    // The best start: the smallest partial sum (the earliest of equal ones
                    // is not needed: ties do not occur on random rows).
                    let (mut best, mut begin, mut sum) = (f64::INFINITY, 0, 0.0);
                    for (k, &p) in places.iter().enumerate() {
                        sum += lambda.powi(k as i32) * (1.0 - lambda) * f64::from(z[t - k][p]);
                        if sum < best {
                            best = sum;
                            begin = k;
                        }
                    }
                    let s = best as f32;
                    if s < score[j] {
                        score[j] = s;
                        velocity[j] = v as f32;
                        length[j] = begin as u32 + 1;
                        let mut r = 0f64;
                        for k in (0..=begin).rev() {
                            r = short * r + (1.0 - short) * f64::from(z[t - k][places[k]]);
                        }
                        recent[j] = (r / (1.0 - short.powi(begin as i32 + 1))) as f32;
                    }
                }
            }
            let path =
                PathRow { score: &score, velocity: &velocity, length: &length, recent: &recent };
            decide(params, t as u64, &path, &rows[t], &Aliases::default(), &mut state)
        })
        .collect()
}
