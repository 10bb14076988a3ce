//! The tracks behind the detections: an agent the detector misses for a frame is not dropped
//! from the agent tokens but coasted, kept at its last detected state moved at its last
//! detected velocity, for up to `max_coast` planning frames, as a driving stack's tracker
//! predicts a track between the detector outputs that update it. The length follows
//! CenterPoint's nuScenes tracker, which keeps an unmatched track for `max_age` = 3 frames at
//! nuScenes' 2 Hz key frames, the rate of our scene frames (it keeps it to re-associate it and
//! leaves it out of its output; reporting the prediction meanwhile is our choice, the one a
//! planner needs). Without it a stopped car the planner has been waiting behind vanishes for
//! a whole 0.5 s plan whenever a 3 % miss falls on it, and the plan of that frame drives into
//! it. Off by default
//! (`DetectionModel::max_coast` 0; `--coast-frames` on `diver eval` and `diver perception`).
//!
//! Association is the simulator's agent id (an oracle tracker): a coasted track is always a
//! real agent still in the scene, so the tracker adds no ghosts and no id switches, only the
//! latency of a track that is not updated.

use std::collections::HashMap;

use diver_geom::{P2, Se2, V2};

/// A track's last detected state, world frame.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Track {
    position: P2,
    yaw: f64,
    velocity: V2,
    /// Simulation time of the detection (s).
    t: f64,
    /// Frames since then.
    missed: usize,
}

/// A coasted track, world frame, at the time it was asked for.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Coasted {
    pub position: P2,
    pub yaw: f64,
    pub velocity: V2,
}

/// One episode's tracks, keyed by agent id; a new episode starts with an empty tracker.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Tracker {
    tracks: HashMap<i64, Track>,
}

impl Tracker {
    /// Starts a frame: every track has now gone one more frame without a detection.
    pub fn begin_frame(&mut self) {
        for track in self.tracks.values_mut() {
            track.missed += 1;
        }
    }

    /// The detector saw agent `id` at this state (world frame) at time `t`.
    pub fn update(&mut self, id: i64, position: P2, yaw: f64, velocity: V2, t: f64) {
        self.tracks.insert(
            id,
            Track {
                position,
                yaw,
                velocity,
                t,
                missed: 0,
            },
        );
    }

    /// The track of agent `id`, moved at constant velocity to time `t`, while it has been
    /// missed for at most `max_coast` frames; `None` past that (or never detected).
    pub fn coast(&self, id: i64, t: f64, max_coast: usize) -> Option<Coasted> {
        let track = self.tracks.get(&id)?;
        (track.missed >= 1 && track.missed <= max_coast).then(|| Coasted {
            position: track.position + track.velocity * (t - track.t).max(0.0),
            yaw: track.yaw,
            velocity: track.velocity,
        })
    }

    /// Ends a frame: tracks missed for longer than `max_coast` frames are dropped.
    pub fn end_frame(&mut self, max_coast: usize) {
        self.tracks.retain(|_, track| track.missed <= max_coast);
    }

    pub fn len(&self) -> usize {
        self.tracks.len()
    }

    pub fn is_empty(&self) -> bool {
        self.tracks.is_empty()
    }
}

/// The ego-frame state a coasted track is reported at.
pub fn to_ego(pose: &Se2, c: &Coasted) -> (P2, f64, V2) {
    (
        pose.to_local(c.position),
        pose.yaw_to_local(c.yaw),
        pose.vec_to_local(c.velocity),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_missed_track_coasts_at_its_velocity_then_drops() {
        let mut tr = Tracker::default();
        tr.begin_frame();
        tr.update(7, P2::new(10.0, 0.0), 0.0, V2::new(2.0, 0.0), 1.0);
        tr.end_frame(2);
        // Detected this frame: nothing to coast.
        assert_eq!(tr.coast(7, 1.0, 2), None);
        for (frame, t) in [(1, 1.5), (2, 2.0)] {
            tr.begin_frame();
            let c = tr.coast(7, t, 2).map(|c| c.position);
            assert_eq!(
                c,
                Some(P2::new(10.0 + 2.0 * (t - 1.0), 0.0)),
                "frame {frame}"
            );
            tr.end_frame(2);
        }
        tr.begin_frame();
        assert_eq!(
            tr.coast(7, 2.5, 2),
            None,
            "a third miss is past max_coast 2"
        );
        tr.end_frame(2);
        assert!(tr.is_empty());
        assert_eq!(tr.coast(8, 1.0, 2), None, "never detected");
    }

    #[test]
    fn no_coasting_at_max_coast_zero() {
        let mut tr = Tracker::default();
        tr.begin_frame();
        tr.update(1, P2::new(0.0, 0.0), 0.0, V2::new(0.0, 0.0), 0.0);
        tr.end_frame(0);
        tr.begin_frame();
        assert_eq!(tr.coast(1, 0.5, 0), None);
        tr.end_frame(0);
        assert!(tr.is_empty());
    }
}
