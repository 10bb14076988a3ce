//! The topic table: every bus topic, its schema id, QoS and sizes, in one place.
//!
//! Sizing matters: iceoryx2 preallocates `max_payload × (max_subscribers × (buffer + borrowed)
//! + history + loans)` bytes of shared memory per publisher, so each topic gets what it needs.

/// Delivery semantics of a topic.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub enum Qos {
    /// Safe overflow: a slow subscriber loses the oldest samples, the publisher never blocks.
    LatestOnly,
    /// Backpressure: the publisher waits for a slow subscriber (and counts the waits); samples
    /// are only dropped when a subscriber stays full past `block_timeout_ms` (counted).
    Lossless,
}

/// One row of the topic table.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct TopicSpec {
    /// Bus name (the iceoryx2 service is `diver/<name>`; zenoh key `diver/<name>`).
    pub name: &'static str,
    /// Schema id carried in every header of this topic.
    pub schema_id: u32,
    pub qos: Qos,
    /// Largest payload in bytes.
    pub max_payload: usize,
    /// Samples a late subscriber receives on connect.
    pub history: usize,
    /// Samples a subscriber can queue.
    pub buffer: usize,
    pub max_publishers: usize,
    pub max_subscribers: usize,
    /// Longest a lossless publisher waits for a full subscriber before dropping (and counting).
    pub block_timeout_ms: u64,
    /// "static" topics (map, config) are re-sent first by replay after a seek.
    pub is_static: bool,
    pub description: &'static str,
}

const MIB: usize = 1 << 20;

const fn topic(
    name: &'static str,
    schema_id: u32,
    qos: Qos,
    max_payload: usize,
    description: &'static str,
) -> TopicSpec {
    TopicSpec {
        name,
        schema_id,
        qos,
        max_payload,
        history: 0,
        buffer: 8,
        max_publishers: 2,
        max_subscribers: 8,
        block_timeout_ms: 2_000,
        is_static: false,
        description,
    }
}

/// Scene frames: perception → planner, rewarder, recorder, bridge.
pub const SCENE: TopicSpec = topic(
    "scene",
    1,
    Qos::Lossless,
    MIB,
    "scene frame per world per planning step: cameras+K/T, agents, map, ego, GT + reference GTs",
);
/// Plan frames: planner → perception (the chosen trajectory), rewarder, recorder.
pub const PLAN: TopicSpec = topic(
    "plan",
    2,
    Qos::Lossless,
    MIB,
    "plan frame: M modes, scores, selection, chosen, denoising chain, per-step log-probs, seed",
);
/// Weights: rewarder → planner, hot-swapped between frames. A late planner gets the newest.
pub const WEIGHTS: TopicSpec = TopicSpec {
    history: 1,
    buffer: 2,
    max_subscribers: 4,
    ..topic(
        "weights",
        3,
        Qos::LatestOnly,
        32 * MIB,
        "planner weights as safetensors bytes + version",
    )
};
/// Learner metrics (JSON): rewarder → monitors, recorder.
pub const METRICS: TopicSpec = TopicSpec {
    history: 1,
    ..topic(
        "metrics",
        4,
        Qos::LatestOnly,
        64 * 1024,
        "learner metrics (JSON): losses, rewards per term, KL, clip fraction, Div, updates/s",
    )
};
/// Per-mode rewards of each rollout: rewarder → recorder.
pub const REWARDS: TopicSpec = topic(
    "rewards",
    5,
    Qos::Lossless,
    256 * 1024,
    "per-mode reward terms of each rollout + JSON summary",
);
/// Episode summaries: perception → recorder, monitors.
pub const EPISODE: TopicSpec = topic(
    "episode",
    6,
    Qos::Lossless,
    64 * 1024,
    "episode summary (JSON): route completion, infractions, progress, comfort, score",
);
/// The current map in world coordinates (static: re-sent after seeks).
pub const MAP: TopicSpec = TopicSpec {
    history: 1,
    buffer: 2,
    is_static: true,
    ..topic(
        "map",
        7,
        Qos::LatestOnly,
        4 * MIB,
        "lanes and road edges of the loaded map, world frame (static)",
    )
};
/// Session configuration (static): launch file, seeds, model config as JSON.
pub const CONFIG: TopicSpec = TopicSpec {
    history: 1,
    buffer: 2,
    is_static: true,
    ..topic(
        "config",
        8,
        Qos::LatestOnly,
        256 * 1024,
        "session configuration (JSON): launch file, seeds, model config (static)",
    )
};
/// IPC benchmark payloads (up to 16 MiB).
pub const BENCH: TopicSpec = TopicSpec {
    buffer: 4,
    max_publishers: 1,
    max_subscribers: 2,
    ..topic(
        "bench",
        100,
        Qos::Lossless,
        16 * MIB + 4096,
        "IPC benchmark payloads",
    )
};
/// Lossless test topic with a tiny buffer (backpressure tests and examples).
pub const TEST_LOSSLESS: TopicSpec = TopicSpec {
    buffer: 2,
    block_timeout_ms: 300,
    ..topic("test_lossless", 101, Qos::Lossless, 64 * 1024, "tests")
};
/// Latest-only test topic with a tiny buffer.
pub const TEST_LATEST: TopicSpec = TopicSpec {
    buffer: 2,
    history: 1,
    ..topic("test_latest", 102, Qos::LatestOnly, 64 * 1024, "tests")
};

/// Every topic, in table order.
pub const ALL: &[TopicSpec] = &[
    SCENE,
    PLAN,
    WEIGHTS,
    METRICS,
    REWARDS,
    EPISODE,
    MAP,
    CONFIG,
    BENCH,
    TEST_LOSSLESS,
    TEST_LATEST,
];

/// The topics a pipeline records and mirrors by default (not the bench/test ones).
pub fn pipeline() -> impl Iterator<Item = &'static TopicSpec> {
    ALL.iter().filter(|t| t.schema_id < 100)
}

/// Looks a topic up by name.
pub fn by_name(name: &str) -> crate::Result<&'static TopicSpec> {
    ALL.iter()
        .find(|t| t.name == name)
        .ok_or_else(|| crate::BusError::UnknownTopic(name.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_and_schema_ids_are_unique() {
        for (i, a) in ALL.iter().enumerate() {
            for b in &ALL[i + 1..] {
                assert_ne!(a.name, b.name);
                assert_ne!(a.schema_id, b.schema_id);
            }
        }
        assert_eq!(by_name("plan").unwrap().schema_id, 2);
        assert!(by_name("nope").is_err());
    }
}
