//! Which Foxglove messages a stream of bus frames implies, and when: every scene its entities,
//! cameras and ego transform; per world the lanes and camera transforms once per `period`; the
//! map when it arrives and again every `period` (so a viewer that seeks, or joins late, finds
//! it). One state machine for both sinks of the Foxglove view: the session file
//! ([`crate::SessionWriter`]) and the live WebSocket server (`diver viz`).

use std::collections::HashMap;
use std::time::Duration;

use diver_bus::{FrameView, OwnedFrame, TopicSpec, topics};

use crate::viz::{self, VizMessage};

/// The periodic state of the Foxglove view.
#[derive(Debug)]
pub struct VizDeriver {
    period_ns: u64,
    /// Log time each world's lanes and camera transforms were last derived.
    lanes_written: HashMap<u64, u64>,
    /// The newest map frame and when its view was last derived.
    map: Option<(OwnedFrame, u64)>,
}

impl VizDeriver {
    pub fn new(period: Duration) -> VizDeriver {
        VizDeriver {
            period_ns: period.as_nanos() as u64,
            lanes_written: HashMap::new(),
            map: None,
        }
    }

    /// The Foxglove messages of one frame received at `log_time` (UNIX ns).
    pub fn frame(
        &mut self,
        spec: &TopicSpec,
        view: &FrameView<'_>,
        log_time: u64,
    ) -> Vec<VizMessage> {
        let mut out = Vec::new();
        match spec.name {
            n if n == topics::SCENE.name => {
                out.extend(viz::scene(view, log_time));
                let world = view.header().frame_id;
                let due = self
                    .lanes_written
                    .get(&world)
                    .is_none_or(|t| log_time >= t + self.period_ns);
                if due {
                    self.lanes_written.insert(world, log_time);
                    out.extend(viz::camera_transforms(view, log_time));
                    out.extend(viz::scene_lanes(view, log_time));
                }
            }
            n if n == topics::PLAN.name => out.extend(viz::plan(view, log_time)),
            n if n == topics::MAP.name => {
                self.map = Some((view.to_owned(), log_time));
                out.extend(viz::map(view, log_time));
            }
            n if n == topics::REWARDS.name => out.extend(viz::rewards(view)),
            n if n == topics::METRICS.name || n == topics::EPISODE.name => {
                out.extend(viz::json_frame(view, n));
            }
            _ => {}
        }
        out
    }

    /// Periodic messages due at `now` (the map again once `period` has passed).
    pub fn tick(&mut self, now: u64) -> Vec<VizMessage> {
        let Some((frame, at)) = self.map.as_mut() else {
            return Vec::new();
        };
        if now < *at + self.period_ns {
            return Vec::new();
        }
        *at = now;
        match frame.view(false) {
            Ok(view) => viz::map(&view, now).into_iter().collect(),
            Err(_) => Vec::new(),
        }
    }

    /// Adopts a map frame carried from a previous file; its view is due at once.
    pub fn resume_map(&mut self, map: OwnedFrame, now: u64) -> Vec<VizMessage> {
        let out = match map.view(false) {
            Ok(view) => viz::map(&view, now).into_iter().collect(),
            Err(_) => Vec::new(),
        };
        self.map = Some((map, now));
        out
    }
}
