//! The message contract: a fixed `#[repr(C)]` user header with a tensor table, over a `[u8]`
//! payload. The header is plain integers without padding, so its bytes are its wire format: the
//! recorder writes them as they are and a Python reader decodes them with `struct` (layout in
//! the README).

use iceoryx2::prelude::ZeroCopySend;

use crate::error::{BusError, Result};

/// Version of this contract. Bump it whenever the header layout or its meaning changes.
pub const CONTRACT_VERSION: u32 = 1;
/// Most tensors one frame can carry.
pub const MAX_TENSORS: usize = 24;
/// Longest tensor name, in bytes (UTF-8, zero-padded).
pub const MAX_NAME: usize = 32;
/// Most dimensions a tensor can have.
pub const MAX_RANK: usize = 4;
/// Every tensor starts at a multiple of this, so typed views need no copy.
pub const TENSOR_ALIGN: usize = 64;

/// Element types a tensor may have.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[repr(u32)]
pub enum DType {
    F32 = 0,
    F64 = 1,
    I32 = 2,
    I64 = 3,
    U8 = 4,
}

impl DType {
    pub const ALL: [DType; 5] = [DType::F32, DType::F64, DType::I32, DType::I64, DType::U8];

    /// Size of one element in bytes.
    pub const fn size(self) -> usize {
        match self {
            DType::F32 | DType::I32 => 4,
            DType::F64 | DType::I64 => 8,
            DType::U8 => 1,
        }
    }

    pub fn from_u32(v: u32) -> Option<DType> {
        DType::ALL.into_iter().find(|d| *d as u32 == v)
    }

    /// numpy's name for the dtype (little-endian), used by the docs and the bridge.
    pub const fn numpy(self) -> &'static str {
        match self {
            DType::F32 => "<f4",
            DType::F64 => "<f8",
            DType::I32 => "<i4",
            DType::I64 => "<i8",
            DType::U8 => "|u1",
        }
    }

    /// The safetensors dtype tag.
    pub const fn safetensors(self) -> &'static str {
        match self {
            DType::F32 => "F32",
            DType::F64 => "F64",
            DType::I32 => "I32",
            DType::I64 => "I64",
            DType::U8 => "U8",
        }
    }
}

/// One row of the tensor table: 72 bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
pub struct TensorEntry {
    /// UTF-8 name, zero-padded.
    pub name: [u8; MAX_NAME],
    /// A [`DType`] as u32.
    pub dtype: u32,
    /// Number of used entries in `shape`.
    pub rank: u32,
    pub shape: [u32; MAX_RANK],
    /// Byte offset into the payload.
    pub offset: u64,
    /// Byte length in the payload.
    pub len: u64,
}

impl TensorEntry {
    /// An unused row.
    pub const EMPTY: TensorEntry = TensorEntry {
        name: [0; MAX_NAME],
        dtype: 0,
        rank: 0,
        shape: [0; MAX_RANK],
        offset: 0,
        len: 0,
    };
}

impl Default for TensorEntry {
    fn default() -> Self {
        TensorEntry::EMPTY
    }
}

impl TensorEntry {
    /// The name as text; invalid UTF-8 is reported as an error by validation.
    pub fn name_str(&self) -> Result<&str> {
        let end = self.name.iter().position(|b| *b == 0).unwrap_or(MAX_NAME);
        std::str::from_utf8(&self.name[..end])
            .map_err(|_| BusError::InvalidFrame("tensor name is not UTF-8".into()))
    }

    pub fn shape(&self) -> &[u32] {
        &self.shape[..(self.rank as usize).min(MAX_RANK)]
    }

    pub fn numel(&self) -> u64 {
        self.shape().iter().map(|d| *d as u64).product()
    }
}

/// The iceoryx2 user header of every diver sample: 1 800 bytes, no padding.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[type_name("diver::FrameHeader")]
#[repr(C)]
pub struct FrameHeader {
    /// [`CONTRACT_VERSION`] of the writer.
    pub contract_version: u32,
    /// Schema id of the topic (see `topics`).
    pub schema_id: u32,
    /// Per-publisher sequence number, from 0.
    pub sequence: u64,
    /// Simulation time in ns (0 when not applicable).
    pub sim_time_ns: i64,
    /// Wall-clock time (UNIX epoch, ns) at send.
    pub wall_time_ns: i64,
    /// Which world / camera / stream this frame belongs to.
    pub frame_id: u64,
    /// Version of the planner weights that produced (or are carried by) this frame.
    pub weights_version: u64,
    /// Sequence number of the frame this one answers (a plan answers a scene), else u64::MAX.
    pub reply_to: u64,
    /// Bytes of payload in use.
    pub payload_len: u64,
    /// Rows of `tensors` in use.
    pub n_tensors: u32,
    pub reserved: u32,
    pub tensors: [TensorEntry; MAX_TENSORS],
}

/// Size of the header's wire form.
pub const HEADER_BYTES: usize = std::mem::size_of::<FrameHeader>();
const _: () = assert!(HEADER_BYTES == 72 + 72 * MAX_TENSORS);

impl FrameHeader {
    /// A header with an empty tensor table.
    pub const EMPTY: FrameHeader = FrameHeader {
        contract_version: CONTRACT_VERSION,
        schema_id: 0,
        sequence: 0,
        sim_time_ns: 0,
        wall_time_ns: 0,
        frame_id: 0,
        weights_version: 0,
        reply_to: u64::MAX,
        payload_len: 0,
        n_tensors: 0,
        reserved: 0,
        tensors: [TensorEntry::EMPTY; MAX_TENSORS],
    };
}

impl Default for FrameHeader {
    fn default() -> Self {
        FrameHeader::EMPTY
    }
}

impl FrameHeader {
    /// The header's bytes as they sit in shared memory (its wire form, native = little endian).
    pub fn as_bytes(&self) -> &[u8] {
        // SAFETY: repr(C), only integer fields, no padding (checked by the const assert above).
        unsafe { std::slice::from_raw_parts((self as *const Self).cast::<u8>(), HEADER_BYTES) }
    }

    /// Reads a header from its wire form (e.g. a recorded message). Every bit pattern is a valid
    /// header; the tensor table is checked later against the payload.
    pub fn from_bytes(bytes: &[u8]) -> Result<FrameHeader> {
        if bytes.len() < HEADER_BYTES {
            return Err(BusError::InvalidFrame(format!(
                "header needs {HEADER_BYTES} bytes, got {}",
                bytes.len()
            )));
        }
        // SAFETY: length checked; FrameHeader is plain old data, any bit pattern is valid.
        Ok(unsafe { std::ptr::read_unaligned(bytes.as_ptr().cast::<FrameHeader>()) })
    }

    /// The used rows of the tensor table.
    pub fn entries(&self) -> &[TensorEntry] {
        &self.tensors[..(self.n_tensors as usize).min(MAX_TENSORS)]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn header_bytes_round_trip() {
        let mut h = FrameHeader {
            sequence: 7,
            frame_id: 3,
            ..Default::default()
        };
        h.tensors[0].name[..2].copy_from_slice(b"gt");
        h.n_tensors = 1;
        let back = FrameHeader::from_bytes(h.as_bytes()).unwrap();
        assert_eq!(back, h);
        assert!(FrameHeader::from_bytes(&h.as_bytes()[..10]).is_err());
    }

    #[test]
    fn dtype_codes_are_stable() {
        for d in DType::ALL {
            assert_eq!(DType::from_u32(d as u32), Some(d));
        }
        assert_eq!(DType::from_u32(99), None);
    }
}
