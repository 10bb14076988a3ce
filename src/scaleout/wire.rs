//! The scale-out wire form of a bus frame and the key space.
//!
//! A frame travels as its header's bytes (the iceoryx2 user header, `HEADER_BYTES`, little
//! endian) followed by the used payload: exactly what sits in shared memory, so the receiver
//! checks it with the same contract ([`diver_bus::frame::validate`]) every bus reader uses and
//! republishes it without re-encoding. The actor id rides in the key and in the upper 32 bits of
//! the header's `frame_id` (world index in the lower 32), so frames of different actors never
//! collide in the learner's scene/plan pairing, and the recorder keeps which actor made what.

use anyhow::{Result, anyhow};
use diver_bus::{FrameHeader, HEADER_BYTES, OwnedFrame, TopicSpec};

/// `diver/<session>/rollout/<actor>`.
pub fn rollout_key(session: &str, actor: u32) -> String {
    format!("diver/{session}/rollout/{actor}")
}
/// `diver/<session>/rollout/*`: what the ingress subscribes to.
pub fn rollout_keys(session: &str) -> String {
    format!("diver/{session}/rollout/*")
}
/// `diver/<session>/weights`.
pub fn weights_key(session: &str) -> String {
    format!("diver/{session}/weights")
}

/// The actor id at the end of a rollout key.
pub fn actor_of_key(key: &str) -> Option<u32> {
    key.rsplit('/').next()?.parse().ok()
}

/// Puts the actor id into the upper half of `frame_id`.
pub fn tag_frame_id(frame_id: u64, actor: u32) -> u64 {
    (u64::from(actor) << 32) | (frame_id & 0xffff_ffff)
}
/// The actor id a tagged `frame_id` carries.
pub fn actor_of_frame_id(frame_id: u64) -> u32 {
    (frame_id >> 32) as u32
}

/// Header bytes then the used payload.
pub fn encode(header: &FrameHeader, payload: &[u8]) -> Vec<u8> {
    let used = payload
        .get(..header.payload_len as usize)
        .unwrap_or(payload);
    let mut out = Vec::with_capacity(HEADER_BYTES + used.len());
    out.extend_from_slice(header.as_bytes());
    out.extend_from_slice(used);
    out
}

/// Why a received sample was refused (each is counted by the receiver).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Refusal {
    /// Shorter than a header, or the payload does not match `payload_len`.
    Truncated,
    /// The tensor table does not fit the payload, unknown dtype, NaN/inf, wrong contract...
    Contract,
    /// A schema id that does not belong on this key (e.g. weights on a rollout key).
    Topic,
    /// Larger than the topic's `max_payload`.
    TooLarge,
    /// `frame_id` names another actor than the key.
    ActorMismatch,
}

/// Parses and validates one received frame for `allowed` topics; never panics on any input.
pub fn decode(
    bytes: &[u8],
    allowed: &[&'static TopicSpec],
) -> Result<(OwnedFrame, &'static TopicSpec), Refusal> {
    if bytes.len() < HEADER_BYTES {
        return Err(Refusal::Truncated);
    }
    let (h, payload) = bytes.split_at(HEADER_BYTES);
    let header = FrameHeader::from_bytes(h).map_err(|_| Refusal::Truncated)?;
    if header.payload_len != payload.len() as u64 {
        return Err(Refusal::Truncated);
    }
    let spec = allowed
        .iter()
        .copied()
        .find(|t| t.schema_id == header.schema_id)
        .ok_or(Refusal::Topic)?;
    if payload.len() > spec.max_payload {
        return Err(Refusal::TooLarge);
    }
    let frame = OwnedFrame::from_parts(header, payload);
    frame.view(true).map_err(|_| Refusal::Contract)?;
    Ok((frame, spec))
}

/// A zenoh sample's payload as one contiguous buffer.
pub fn sample_bytes(sample: &zenoh::sample::Sample) -> std::borrow::Cow<'_, [u8]> {
    sample.payload().to_bytes()
}

/// Small JSON attachment: who sent it, which topic (for tools; the receiver trusts the header).
#[derive(Debug, serde::Serialize, serde::Deserialize)]
pub struct Attachment {
    pub actor: u32,
    pub topic: String,
}

pub fn attachment(actor: u32, topic: &str) -> Result<Vec<u8>> {
    serde_json::to_vec(&Attachment {
        actor,
        topic: topic.to_string(),
    })
    .map_err(|e| anyhow!("attachment: {e}"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use diver_bus::{FrameLayout, TensorSpec, TensorsMut, schema, topics};

    fn scene_like() -> OwnedFrame {
        let layout = FrameLayout::new(&[TensorSpec::f32(schema::scene::EGO.name, &[8])]).unwrap();
        let mut f = OwnedFrame::with_layout(&layout);
        f.f32_mut(schema::scene::EGO.name)
            .unwrap()
            .copy_from_slice(&[1.0; 8]);
        f.header_mut().schema_id = topics::SCENE.schema_id;
        f.header_mut().frame_id = tag_frame_id(3, 7);
        f
    }

    #[test]
    fn round_trip_keeps_header_and_payload() {
        let f = scene_like();
        let bytes = encode(f.header(), f.payload());
        let (back, spec) = decode(&bytes, &[&topics::SCENE, &topics::PLAN]).unwrap();
        assert_eq!(spec.name, "scene");
        assert_eq!(back.header(), f.header());
        assert_eq!(back.payload(), f.payload());
        assert_eq!(actor_of_frame_id(back.header().frame_id), 7);
    }

    #[test]
    fn bad_frames_are_refused_not_panicking() {
        let f = scene_like();
        let good = encode(f.header(), f.payload());
        assert_eq!(
            decode(&good[..100], &[&topics::SCENE]).unwrap_err(),
            Refusal::Truncated
        );
        assert_eq!(
            decode(&good[..good.len() - 1], &[&topics::SCENE]).unwrap_err(),
            Refusal::Truncated
        );
        assert_eq!(
            decode(&good, &[&topics::WEIGHTS]).unwrap_err(),
            Refusal::Topic
        );
        // A NaN in a float tensor.
        let mut nan = good.clone();
        let at = HEADER_BYTES;
        nan[at..at + 4].copy_from_slice(&f32::NAN.to_le_bytes());
        assert_eq!(
            decode(&nan, &[&topics::SCENE]).unwrap_err(),
            Refusal::Contract
        );
        // A tensor table pointing past the payload.
        let mut h = *f.header();
        h.tensors[0].offset = 1 << 40;
        let oob = encode(&h, f.payload());
        assert_eq!(
            decode(&oob, &[&topics::SCENE]).unwrap_err(),
            Refusal::Contract
        );
        // Random bytes of every length up to a few headers never panic.
        let mut x = 0x9e37_79b9_7f4a_7c15u64;
        for len in (0..4 * HEADER_BYTES).step_by(37) {
            let junk: Vec<u8> = (0..len)
                .map(|_| {
                    x ^= x << 13;
                    x ^= x >> 7;
                    x ^= x << 17;
                    x as u8
                })
                .collect();
            assert!(decode(&junk, &[&topics::SCENE, &topics::PLAN]).is_err());
        }
    }

    #[test]
    fn keys_and_ids() {
        assert_eq!(rollout_key("s1", 2), "diver/s1/rollout/2");
        assert_eq!(actor_of_key("diver/s1/rollout/2"), Some(2));
        assert_eq!(actor_of_key("diver/s1/rollout/x"), None);
        assert_eq!(actor_of_frame_id(tag_frame_id(u64::MAX, 5)), 5);
    }
}
