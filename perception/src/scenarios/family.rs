//! The scenario families.

use serde::Serialize;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Family {
    /// Follow a slower lead vehicle on a real map.
    CarFollowing,
    /// Merge where two lanes join; a reactive agent arrives on the other lane.
    Merging,
    /// A slow vehicle ahead, a free neighbour lane: overtake.
    Overtaking,
    /// The lead vehicle stops hard, or a neighbour cuts in.
    EmergencyBrake,
    /// Cross a lane that another vehicle is using (intersection / roundabout).
    GiveWay,
    /// The route needs a lane change.
    LaneChange,
    /// A recorded NGSIM scene: agents replay, the ego is a pseudo-ego whose GT is its log.
    Recorded,
}

impl Family {
    pub const ALL: [Family; 7] = [
        Family::CarFollowing,
        Family::Merging,
        Family::Overtaking,
        Family::EmergencyBrake,
        Family::GiveWay,
        Family::LaneChange,
        Family::Recorded,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Family::CarFollowing => "car_following",
            Family::Merging => "merging",
            Family::Overtaking => "overtaking",
            Family::EmergencyBrake => "emergency_brake",
            Family::GiveWay => "give_way",
            Family::LaneChange => "lane_change",
            Family::Recorded => "recorded",
        }
    }

    /// Id carried in the scene `info` slot FAMILY.
    pub fn id(self) -> i32 {
        Family::ALL.iter().position(|f| *f == self).unwrap_or(0) as i32
    }

    pub fn description(self) -> &'static str {
        match self {
            Family::CarFollowing => "follow a slower lead vehicle (IDM) along a real-map route",
            Family::Merging => {
                "merge where two lanes join while a reactive agent arrives on the other"
            }
            Family::Overtaking => "pass a slow vehicle using a free same-direction neighbour lane",
            Family::EmergencyBrake => "the lead vehicle brakes to a stop, or a neighbour cuts in",
            Family::GiveWay => {
                "cross a conflicting lane at an unsignalised intersection/roundabout"
            }
            Family::LaneChange => "the route continues in the neighbour lane: change lanes in time",
            Family::Recorded => {
                "recorded NGSIM traffic replayed around a pseudo-ego (GT = its log)"
            }
        }
    }

    /// Sub-folders of `commonroad/` whose files the family draws from, most suitable first.
    pub fn sources(self) -> &'static [&'static str] {
        match self {
            Family::Recorded => &["ngsim/US101", "ngsim/Lankershim"],
            Family::GiveWay => &[
                "maps/INTERACTION",
                "maps/rounD",
                "maps/inD",
                "maps/sind",
                "maps/uniD",
                "maps/mona",
            ],
            Family::Merging => &["maps/INTERACTION", "maps/exiD", "maps/tumdot"],
            Family::Overtaking | Family::LaneChange => &[
                "maps/exiD",
                "maps/INTERACTION",
                "maps/tumdot",
                "ngsim/US101",
            ],
            Family::CarFollowing | Family::EmergencyBrake => &[
                "maps/exiD",
                "maps/INTERACTION",
                "maps/inD",
                "maps/rounD",
                "ngsim/US101",
            ],
        }
    }
}
