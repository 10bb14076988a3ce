//! How bus frames travel over zenoh (bridge → monitors, Python): a JSON-only frame (one `json`
//! u8 tensor) goes as its JSON text with `application/json;diver/<topic>`; any other frame
//! goes as safetensors bytes (`application/octet-stream;safetensors:diver/<topic>`), which
//! `safetensors.numpy.load(bytes)` decodes. Every sample carries the frame header as a JSON
//! attachment (and, for safetensors, also in `__metadata__`).

use std::collections::HashMap;

use anyhow::{Result, anyhow};
use diver_bus::{DType, FrameView, schema};
use safetensors::tensor::{Dtype, TensorView};

/// Header fields mirrored to zenoh.
#[derive(Debug, Clone, Default, serde::Serialize, serde::Deserialize)]
pub struct WireMeta {
    pub topic: String,
    pub contract: u32,
    pub schema_id: u32,
    pub seq: u64,
    pub sim_time_ns: i64,
    pub wall_time_ns: i64,
    pub frame_id: u64,
    pub weights_version: u64,
    /// Frames of this topic the bridge did not forward (rate limit) since the previous one.
    pub skipped: u64,
}

pub fn schema_json(topic: &str) -> String {
    format!("diver/{topic}")
}
pub fn schema_safetensors(topic: &str) -> String {
    format!("safetensors:diver/{topic}")
}

fn st_dtype(d: DType) -> Dtype {
    match d {
        DType::F32 => Dtype::F32,
        DType::F64 => Dtype::F64,
        DType::I32 => Dtype::I32,
        DType::I64 => Dtype::I64,
        DType::U8 => Dtype::U8,
    }
}

/// Whether a frame is a JSON record (a single `json` u8 tensor).
pub fn is_json(view: &FrameView<'_>) -> bool {
    schema::json::is_json_frame(view)
}

/// Encodes a frame: (payload bytes, is_json).
pub fn encode(view: &FrameView<'_>, meta: &WireMeta) -> Result<(Vec<u8>, bool)> {
    if is_json(view) {
        let bytes = view.u8(schema::json::JSON.name)?.data.to_vec();
        return Ok((bytes, true));
    }
    let mut tensors = Vec::new();
    for t in view.tensors() {
        let shape: Vec<usize> = t.shape.iter().map(|d| *d as usize).collect();
        let tv = TensorView::new(st_dtype(t.dtype), shape, t.bytes)
            .map_err(|e| anyhow!("tensor '{}': {e}", t.name))?;
        tensors.push((t.name.to_string(), tv));
    }
    let mut md = HashMap::new();
    md.insert("diver".to_string(), serde_json::to_string(meta)?);
    let bytes =
        safetensors::serialize(tensors, Some(md)).map_err(|e| anyhow!("safetensors: {e}"))?;
    Ok((bytes, false))
}

/// One decoded tensor (monitor side).
pub struct DecodedTensor {
    pub name: String,
    pub dtype: String,
    pub shape: Vec<usize>,
    pub preview: Vec<f64>,
}

/// Decodes a safetensors payload into names, shapes and the first few values.
pub fn decode_safetensors(bytes: &[u8], preview: usize) -> Result<Vec<DecodedTensor>> {
    let st =
        safetensors::SafeTensors::deserialize(bytes).map_err(|e| anyhow!("safetensors: {e}"))?;
    let mut names: Vec<String> = st.names().into_iter().map(|n| n.to_string()).collect();
    names.sort();
    let mut out = Vec::new();
    for name in names {
        let t = st.tensor(&name).map_err(|e| anyhow!("{e}"))?;
        let data = t.data();
        let vals: Vec<f64> = match t.dtype() {
            Dtype::F32 => data
                .chunks_exact(4)
                .take(preview)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]) as f64)
                .collect(),
            Dtype::F64 => data
                .chunks_exact(8)
                .take(preview)
                .map(|c| f64::from_le_bytes(c.try_into().unwrap_or([0; 8])))
                .collect(),
            Dtype::I32 => data
                .chunks_exact(4)
                .take(preview)
                .map(|c| i32::from_le_bytes([c[0], c[1], c[2], c[3]]) as f64)
                .collect(),
            Dtype::I64 => data
                .chunks_exact(8)
                .take(preview)
                .map(|c| i64::from_le_bytes(c.try_into().unwrap_or([0; 8])) as f64)
                .collect(),
            Dtype::U8 => data.iter().take(preview).map(|b| *b as f64).collect(),
            _ => Vec::new(),
        };
        out.push(DecodedTensor {
            name,
            dtype: format!("{:?}", t.dtype()),
            shape: t.shape().to_vec(),
            preview: vals,
        });
    }
    Ok(out)
}

/// The zenoh config diver uses: peer mode, no multicast scouting, short open timeout.
pub fn zenoh_config(listen: &[&str], connect: &[&str]) -> Result<zenoh::Config> {
    let mut c = zenoh::Config::default();
    let list = |v: &[&str]| serde_json::to_string(v).unwrap_or_else(|_| "[]".into());
    for (k, v) in [
        ("mode", "\"peer\"".to_string()),
        ("scouting/multicast/enabled", "false".into()),
        ("scouting/gossip/enabled", "false".into()),
        ("transport/unicast/open_timeout", "1000".into()),
        ("listen/endpoints", list(listen)),
        ("connect/endpoints", list(connect)),
    ] {
        c.insert_json5(k, &v)
            .map_err(|e| anyhow!("zenoh config {k}={v}: {e}"))?;
    }
    Ok(c)
}

#[cfg(test)]
mod tests {
    use super::*;
    use diver_bus::{FrameLayout, OwnedFrame, TensorSpec, TensorsMut};

    #[test]
    fn safetensors_round_trip() {
        let layout = FrameLayout::new(&[
            TensorSpec::f32(schema::scene::GT.name, &[6, 2]),
            TensorSpec::i32(schema::scene::COMMAND.name, &[1]),
        ])
        .unwrap();
        let mut f = OwnedFrame::with_layout(&layout);
        f.f32_mut(schema::scene::GT.name)
            .unwrap()
            .copy_from_slice(&[2.5; 12]);
        f.i32_mut(schema::scene::COMMAND.name).unwrap()[0] = 2;
        let view = f.view(true).unwrap();
        let (bytes, json) = encode(&view, &WireMeta::default()).unwrap();
        assert!(!json);
        let back = decode_safetensors(&bytes, 3).unwrap();
        assert_eq!(back[0].name, "command");
        assert_eq!(back[0].preview, vec![2.0]);
        assert_eq!(back[1].shape, vec![6, 2]);
        assert_eq!(back[1].preview, vec![2.5; 3]);
    }
}
