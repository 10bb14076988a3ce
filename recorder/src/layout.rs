//! The exact channels: one MCAP channel per bus topic whose messages are the frame as received,
//! `FrameHeader` bytes followed by the payload bytes, so replay is bit-exact and any reader can
//! decode a frame with `struct` + numpy. The schema record carries this layout as JSON (also
//! written out in recorder/README.md), and the topic's tensors and slots as the bus schema
//! describes them (`diver_bus::schema::describe`).

use std::collections::BTreeMap;

use diver_bus::contract::{MAX_NAME, MAX_RANK, MAX_TENSORS};
use diver_bus::{CONTRACT_VERSION, DType, HEADER_BYTES, TopicSpec};

/// Message encoding of exact channels.
pub const FRAME_ENCODING: &str = "diver.frame";
/// Schema encoding of exact channels: the schema data is the JSON layout below.
pub const LAYOUT_ENCODING: &str = "diver.frame.layout+json";
/// Channel metadata key naming the bus topic an exact channel carries.
pub const META_BUS_TOPIC: &str = "bus_topic";
/// Channel metadata key, "true" for topics replay re-sends after a seek (map, config).
pub const META_STATIC: &str = "static";

/// Python `struct` format of the fixed part of `FrameHeader` (72 bytes, little endian).
pub const HEADER_STRUCT: &str = "<IIQqqQQQQII";
/// Field names of [`HEADER_STRUCT`], in order.
pub const HEADER_FIELDS: [&str; 11] = [
    "contract_version",
    "schema_id",
    "sequence",
    "sim_time_ns",
    "wall_time_ns",
    "frame_id",
    "weights_version",
    "reply_to",
    "payload_len",
    "n_tensors",
    "reserved",
];
/// Byte offset of the tensor table inside the header.
pub const TABLE_OFFSET: usize = 72;
/// Python `struct` format of one tensor-table row (72 bytes).
pub const ENTRY_STRUCT: &str = "<32sII4IQQ";
/// Bytes of one tensor-table row.
pub const ENTRY_BYTES: usize = 72;

const _: () = assert!(TABLE_OFFSET + ENTRY_BYTES * MAX_TENSORS == HEADER_BYTES);

/// The schema name of a topic's exact channel.
pub fn schema_name(topic: &TopicSpec) -> String {
    format!("diver.Frame.{}", topic.name)
}

/// The JSON layout document stored as the schema of a topic's exact channel.
pub fn layout_schema(topic: &TopicSpec) -> Vec<u8> {
    let dtypes: BTreeMap<String, &str> = DType::ALL
        .iter()
        .map(|d| ((*d as u32).to_string(), d.numpy()))
        .collect();
    let doc = serde_json::json!({
        "format": FRAME_ENCODING,
        "contract_version": CONTRACT_VERSION,
        "byte_order": "little",
        "message": "header (header_bytes) then payload (header.payload_len bytes)",
        "header_bytes": HEADER_BYTES,
        "header_struct": HEADER_STRUCT,
        "header_fields": HEADER_FIELDS,
        "table_offset": TABLE_OFFSET,
        "table_rows_used": "n_tensors",
        "max_tensors": MAX_TENSORS,
        "entry_bytes": ENTRY_BYTES,
        "entry_struct": ENTRY_STRUCT,
        "entry_fields": ["name (UTF-8, zero padded)", "dtype", "rank", "shape[4] (first rank used)", "offset (into payload)", "len (bytes)"],
        "max_name": MAX_NAME,
        "max_rank": MAX_RANK,
        "dtypes": dtypes,
        "topic": {
            "name": topic.name,
            "schema_id": topic.schema_id,
            "qos": format!("{:?}", topic.qos),
            "static": topic.is_static,
            "description": topic.description,
        },
        "tensors": diver_bus::schema::describe(topic),
    });
    // A json! value of strings and numbers always serialises.
    serde_json::to_vec_pretty(&doc).unwrap_or_default()
}

/// Channel metadata of a topic's exact channel.
pub fn channel_metadata(topic: &TopicSpec) -> BTreeMap<String, String> {
    BTreeMap::from([
        (META_BUS_TOPIC.to_string(), topic.name.to_string()),
        (META_STATIC.to_string(), topic.is_static.to_string()),
        ("schema_id".to_string(), topic.schema_id.to_string()),
        ("qos".to_string(), format!("{:?}", topic.qos)),
    ])
}

/// Splits an exact-channel message into header bytes and payload bytes.
pub fn split_message(data: &[u8]) -> Option<(&[u8], &[u8])> {
    (data.len() >= HEADER_BYTES).then(|| data.split_at(HEADER_BYTES))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schema_is_json_naming_the_topic() {
        let doc: serde_json::Value =
            serde_json::from_slice(&layout_schema(&diver_bus::topics::SCENE)).unwrap();
        assert_eq!(doc["topic"]["name"], "scene");
        assert_eq!(doc["header_bytes"], HEADER_BYTES);
        assert_eq!(doc["dtypes"]["4"], "|u1");
        assert_eq!(
            doc["tensors"]["tensors"][0]["name"],
            diver_bus::schema::scene::EGO.name
        );
    }
}
