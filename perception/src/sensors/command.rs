//! The driving command (left / straight / right) and target point, read off the route ahead.

use diver_geom::P2;

use crate::world::World;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Command {
    Left = 0,
    Straight = 1,
    Right = 2,
}

/// Look-ahead along the route for the target point (m).
pub const TARGET_AHEAD: f64 = 30.0;
/// Heading change or lateral offset above which the command turns.
const TURN_ANGLE: f64 = 0.35;
const CHANGE_OFFSET: f64 = 2.0;

/// Command and target point (ego frame) from the route 30 m ahead of `s`, the ego's arc
/// length on the route ([`World::route_s`], computed once per frame).
pub fn route_command(world: &World, s: f64) -> (Command, P2) {
    let path = &world.route.path;
    let pose = world.ego.pose;
    let s_t = (s + TARGET_AHEAD).min(path.length());
    let target = pose.to_local(path.point_at(s_t));
    let turn = diver_geom::wrap_angle(path.heading_at(s_t) - pose.yaw);
    let cmd = if turn > TURN_ANGLE || target.y > CHANGE_OFFSET {
        Command::Left
    } else if turn < -TURN_ANGLE || target.y < -CHANGE_OFFSET {
        Command::Right
    } else {
        Command::Straight
    };
    (cmd, target)
}
