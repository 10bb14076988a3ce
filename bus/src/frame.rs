//! Frame layout (writer side) and validated, borrowed typed views (reader side).
//!
//! A frame is a [`FrameHeader`] whose tensor table points into a byte payload. Writers compute a
//! [`FrameLayout`] from [`TensorSpec`]s, loan exactly that many bytes and fill each tensor in
//! place; readers call [`FrameView::new`], which checks the whole table against the payload
//! once, after which every typed view is a plain borrow.

use crate::contract::{
    CONTRACT_VERSION, DType, FrameHeader, MAX_NAME, MAX_RANK, MAX_TENSORS, TENSOR_ALIGN,
    TensorEntry,
};
use crate::error::{BusError, Result};

/// What a writer wants to put in a frame: a name, a dtype and a shape.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TensorSpec {
    pub name: String,
    pub dtype: DType,
    pub shape: Vec<usize>,
}

impl TensorSpec {
    pub fn new(name: &str, dtype: DType, shape: &[usize]) -> Self {
        TensorSpec {
            name: name.to_string(),
            dtype,
            shape: shape.to_vec(),
        }
    }
    pub fn f32(name: &str, shape: &[usize]) -> Self {
        Self::new(name, DType::F32, shape)
    }
    pub fn f64(name: &str, shape: &[usize]) -> Self {
        Self::new(name, DType::F64, shape)
    }
    pub fn i32(name: &str, shape: &[usize]) -> Self {
        Self::new(name, DType::I32, shape)
    }
    pub fn i64(name: &str, shape: &[usize]) -> Self {
        Self::new(name, DType::I64, shape)
    }
    pub fn u8(name: &str, shape: &[usize]) -> Self {
        Self::new(name, DType::U8, shape)
    }
    /// Bytes of data (without alignment padding).
    pub fn byte_len(&self) -> usize {
        self.shape.iter().product::<usize>() * self.dtype.size()
    }
}

/// The tensor table and payload size for a list of specs.
#[derive(Debug, Clone)]
pub struct FrameLayout {
    pub(crate) entries: Vec<TensorEntry>,
    pub(crate) payload_len: usize,
}

fn align_up(x: usize) -> usize {
    x.div_ceil(TENSOR_ALIGN) * TENSOR_ALIGN
}

impl FrameLayout {
    /// Lays the tensors out back to back, each aligned to [`TENSOR_ALIGN`].
    pub fn new(specs: &[TensorSpec]) -> Result<Self> {
        if specs.len() > MAX_TENSORS {
            return Err(BusError::BadSpec {
                name: specs[MAX_TENSORS].name.clone(),
                why: format!("a frame holds at most {MAX_TENSORS} tensors"),
            });
        }
        let mut entries = Vec::with_capacity(specs.len());
        let mut offset = 0usize;
        for (i, s) in specs.iter().enumerate() {
            let bad = |why: String| BusError::BadSpec {
                name: s.name.clone(),
                why,
            };
            if s.name.is_empty() || s.name.len() > MAX_NAME {
                return Err(bad(format!("name must be 1..={MAX_NAME} bytes")));
            }
            if specs[..i].iter().any(|o| o.name == s.name) {
                return Err(bad("duplicate name".into()));
            }
            if s.shape.len() > MAX_RANK {
                return Err(bad(format!("rank {} > {MAX_RANK}", s.shape.len())));
            }
            let mut e = TensorEntry::default();
            e.name[..s.name.len()].copy_from_slice(s.name.as_bytes());
            e.dtype = s.dtype as u32;
            e.rank = s.shape.len() as u32;
            for (d, &n) in s.shape.iter().enumerate() {
                e.shape[d] = u32::try_from(n).map_err(|_| bad(format!("dim {n} too large")))?;
            }
            offset = align_up(offset);
            e.offset = offset as u64;
            e.len = s.byte_len() as u64;
            offset += s.byte_len();
            entries.push(e);
        }
        Ok(FrameLayout {
            entries,
            payload_len: offset,
        })
    }

    /// Payload bytes this layout needs.
    pub fn payload_len(&self) -> usize {
        self.payload_len
    }

    /// Writes the table into a header (the rest of the header is left to the caller).
    pub fn write_table(&self, h: &mut FrameHeader) {
        h.contract_version = CONTRACT_VERSION;
        h.n_tensors = self.entries.len() as u32;
        h.tensors[..self.entries.len()].copy_from_slice(&self.entries);
        h.payload_len = self.payload_len as u64;
    }
}

/// Plain-old-data element types that tensors can be viewed as.
pub trait Element: bytemuck::Pod {
    const DTYPE: DType;
}
impl Element for f32 {
    const DTYPE: DType = DType::F32;
}
impl Element for f64 {
    const DTYPE: DType = DType::F64;
}
impl Element for i32 {
    const DTYPE: DType = DType::I32;
}
impl Element for i64 {
    const DTYPE: DType = DType::I64;
}
impl Element for u8 {
    const DTYPE: DType = DType::U8;
}

/// Finds a tensor by name in the table.
fn find<'h>(entries: &'h [TensorEntry], name: &str) -> Result<&'h TensorEntry> {
    entries
        .iter()
        .find(|e| e.name_str().map(|n| n == name).unwrap_or(false))
        .ok_or_else(|| BusError::MissingTensor(name.to_string()))
}

/// Finds a tensor by name and checks that it holds `T`.
fn find_typed<'h, T: Element>(entries: &'h [TensorEntry], name: &str) -> Result<&'h TensorEntry> {
    let e = find(entries, name)?;
    let got = DType::from_u32(e.dtype).ok_or_else(|| BusError::InvalidFrame("dtype".into()))?;
    if got != T::DTYPE {
        return Err(BusError::WrongDType {
            tensor: name.into(),
            got,
            want: T::DTYPE,
        });
    }
    Ok(e)
}

fn typed_mut<'a, T: Element>(
    entries: &[TensorEntry],
    payload: &'a mut [u8],
    name: &str,
) -> Result<&'a mut [T]> {
    let e = find_typed::<T>(entries, name)?;
    let bytes = &mut payload[e.offset as usize..(e.offset + e.len) as usize];
    bytemuck::try_cast_slice_mut(bytes)
        .map_err(|err| BusError::InvalidFrame(format!("tensor '{name}': {err:?}")))
}

/// In-place access to the tensors of a frame being written.
pub trait TensorsMut {
    /// The table and the payload bytes.
    fn parts_mut(&mut self) -> (&[TensorEntry], &mut [u8]);

    fn tensor_mut<T: Element>(&mut self, name: &str) -> Result<&mut [T]> {
        let (entries, payload) = self.parts_mut();
        typed_mut(entries, payload, name)
    }
    fn f32_mut(&mut self, name: &str) -> Result<&mut [f32]> {
        self.tensor_mut(name)
    }
    fn f64_mut(&mut self, name: &str) -> Result<&mut [f64]> {
        self.tensor_mut(name)
    }
    fn i32_mut(&mut self, name: &str) -> Result<&mut [i32]> {
        self.tensor_mut(name)
    }
    fn i64_mut(&mut self, name: &str) -> Result<&mut [i64]> {
        self.tensor_mut(name)
    }
    fn u8_mut(&mut self, name: &str) -> Result<&mut [u8]> {
        self.tensor_mut(name)
    }
}

/// A borrowed, typed view of one tensor.
#[derive(Debug, Clone, Copy)]
pub struct TensorView<'a, T> {
    pub data: &'a [T],
    shape: [usize; MAX_RANK],
    rank: usize,
}

impl<'a, T> TensorView<'a, T> {
    pub fn shape(&self) -> &[usize] {
        &self.shape[..self.rank]
    }
    /// Checks the shape, e.g. before copying into a model input; `None` dims match anything.
    pub fn expect_shape(&self, name: &str, want: &[Option<usize>]) -> Result<()> {
        let ok = want.len() == self.rank
            && want
                .iter()
                .zip(self.shape())
                .all(|(w, s)| w.is_none_or(|w| w == *s));
        if ok {
            Ok(())
        } else {
            Err(BusError::InvalidFrame(format!(
                "tensor '{name}' has shape {:?}, expected {want:?}",
                self.shape()
            )))
        }
    }
}

/// An untyped view of one tensor: what generic consumers (recorder, bridge) iterate over.
#[derive(Debug, Clone, Copy)]
pub struct RawTensor<'a> {
    pub name: &'a str,
    pub dtype: DType,
    pub shape: &'a [u32],
    pub bytes: &'a [u8],
}

/// A validated frame: header + payload, borrowed.
#[derive(Debug, Clone, Copy)]
pub struct FrameView<'a> {
    header: &'a FrameHeader,
    payload: &'a [u8],
}

impl<'a> FrameView<'a> {
    /// Validates the tensor table against the payload: version, bounds, dtypes, shapes, names,
    /// and (with `finite_check`) that no f32/f64 element is NaN or infinite.
    pub fn new(header: &'a FrameHeader, payload: &'a [u8], finite_check: bool) -> Result<Self> {
        validate(header, payload, finite_check)?;
        Ok(FrameView { header, payload })
    }

    pub fn header(&self) -> &'a FrameHeader {
        self.header
    }

    /// A frame without tensors.
    pub fn empty() -> FrameView<'static> {
        static EMPTY: FrameHeader = FrameHeader::EMPTY;
        FrameView {
            header: &EMPTY,
            payload: &[],
        }
    }

    /// The payload bytes in use.
    pub fn payload_bytes(&self) -> &'a [u8] {
        &self.payload[..self.header.payload_len as usize]
    }

    pub fn tensor<T: Element>(&self, name: &str) -> Result<TensorView<'a, T>> {
        let e = find_typed::<T>(self.header.entries(), name)?;
        let bytes = &self.payload[e.offset as usize..(e.offset + e.len) as usize];
        let data = bytemuck::try_cast_slice(bytes)
            .map_err(|err| BusError::InvalidFrame(format!("tensor '{name}': {err:?}")))?;
        let mut shape = [0usize; MAX_RANK];
        for (d, s) in e.shape().iter().enumerate() {
            shape[d] = *s as usize;
        }
        Ok(TensorView {
            data,
            shape,
            rank: e.rank as usize,
        })
    }
    pub fn f32(&self, name: &str) -> Result<TensorView<'a, f32>> {
        self.tensor(name)
    }
    pub fn f64(&self, name: &str) -> Result<TensorView<'a, f64>> {
        self.tensor(name)
    }
    pub fn i32(&self, name: &str) -> Result<TensorView<'a, i32>> {
        self.tensor(name)
    }
    pub fn i64(&self, name: &str) -> Result<TensorView<'a, i64>> {
        self.tensor(name)
    }
    pub fn u8(&self, name: &str) -> Result<TensorView<'a, u8>> {
        self.tensor(name)
    }

    /// Whether the frame has a tensor of this name.
    pub fn has(&self, name: &str) -> bool {
        find(self.header.entries(), name).is_ok()
    }

    /// All tensors in table order (already validated).
    pub fn tensors(&self) -> impl Iterator<Item = RawTensor<'a>> + 'a {
        let payload = self.payload;
        self.header.entries().iter().filter_map(move |e| {
            Some(RawTensor {
                name: e.name_str().ok()?,
                dtype: DType::from_u32(e.dtype)?,
                shape: e.shape(),
                bytes: &payload[e.offset as usize..(e.offset + e.len) as usize],
            })
        })
    }

    /// Copies header and payload into an owned frame (e.g. to keep it past the sample).
    pub fn to_owned(&self) -> OwnedFrame {
        OwnedFrame::from_parts(*self.header, self.payload_bytes())
    }
}

/// Checks a header's tensor table against a payload. Never panics on any input.
pub fn validate(h: &FrameHeader, payload: &[u8], finite_check: bool) -> Result<()> {
    let bad = |m: String| Err(BusError::InvalidFrame(m));
    if h.contract_version != CONTRACT_VERSION {
        return Err(BusError::ContractMismatch {
            topic: format!("(frame, schema {})", h.schema_id),
            ours: CONTRACT_VERSION,
            theirs: h.contract_version.to_string(),
        });
    }
    if h.n_tensors as usize > MAX_TENSORS {
        return bad(format!("{} tensors > {MAX_TENSORS}", h.n_tensors));
    }
    if h.payload_len > payload.len() as u64 {
        return bad(format!(
            "payload_len {} exceeds the {} bytes received",
            h.payload_len,
            payload.len()
        ));
    }
    let entries = h.entries();
    for (i, e) in entries.iter().enumerate() {
        let name = e.name_str()?;
        if name.is_empty() {
            return bad(format!("tensor {i} has an empty name"));
        }
        if entries[..i].iter().any(|o| o.name == e.name) {
            return bad(format!("duplicate tensor '{name}'"));
        }
        let Some(dtype) = DType::from_u32(e.dtype) else {
            return bad(format!("tensor '{name}' has unknown dtype {}", e.dtype));
        };
        if e.rank as usize > MAX_RANK {
            return bad(format!("tensor '{name}' has rank {} > {MAX_RANK}", e.rank));
        }
        let want = e
            .shape()
            .iter()
            .try_fold(dtype.size() as u64, |acc, d| acc.checked_mul(*d as u64));
        if want != Some(e.len) {
            return bad(format!(
                "tensor '{name}': length {} does not match shape {:?} of {dtype:?}",
                e.len,
                e.shape()
            ));
        }
        if e.offset % dtype.size() as u64 != 0 {
            return bad(format!(
                "tensor '{name}': offset {} is misaligned",
                e.offset
            ));
        }
        match e.offset.checked_add(e.len) {
            Some(end) if end <= h.payload_len => {}
            _ => {
                return bad(format!(
                    "tensor '{name}': bytes {}..+{} lie outside the payload of {} bytes",
                    e.offset, e.len, h.payload_len
                ));
            }
        }
        if finite_check {
            let bytes = &payload[e.offset as usize..(e.offset + e.len) as usize];
            let first_bad = match dtype {
                DType::F32 => bytes
                    .chunks_exact(4)
                    .position(|c| !f32::from_le_bytes([c[0], c[1], c[2], c[3]]).is_finite()),
                DType::F64 => bytes.chunks_exact(8).position(|c| {
                    let mut b = [0u8; 8];
                    b.copy_from_slice(c);
                    !f64::from_le_bytes(b).is_finite()
                }),
                _ => None,
            };
            if let Some(index) = first_bad {
                return Err(BusError::NonFinite {
                    tensor: name.to_string(),
                    index,
                });
            }
        }
    }
    Ok(())
}

/// A frame that owns its bytes, with the payload kept 64-byte aligned so typed views work.
/// Used for frames read from files, built in tests, or kept past their sample.
#[derive(Debug, Clone)]
pub struct OwnedFrame {
    header: FrameHeader,
    storage: Vec<Aligned>,
    len: usize,
}

#[derive(Debug, Clone, Copy, bytemuck::Zeroable, bytemuck::Pod)]
#[repr(C, align(64))]
struct Aligned([u8; 64]);

impl OwnedFrame {
    fn zeroed(header: FrameHeader, len: usize) -> Self {
        OwnedFrame {
            header,
            storage: vec![Aligned([0; 64]); len.div_ceil(64)],
            len,
        }
    }

    /// Copies a header and payload (not yet validated: call [`OwnedFrame::view`]).
    pub fn from_parts(header: FrameHeader, payload: &[u8]) -> Self {
        let mut f = Self::zeroed(header, payload.len());
        f.payload_mut().copy_from_slice(payload);
        f
    }

    /// Parses the wire form: header bytes, then payload bytes.
    pub fn from_bytes(header: &[u8], payload: &[u8]) -> Result<Self> {
        Ok(Self::from_parts(FrameHeader::from_bytes(header)?, payload))
    }

    /// Starts a frame with this layout, zero-filled, to be filled through [`TensorsMut`].
    pub fn with_layout(layout: &FrameLayout) -> Self {
        let mut h = FrameHeader::default();
        layout.write_table(&mut h);
        Self::zeroed(h, layout.payload_len)
    }

    pub fn header(&self) -> &FrameHeader {
        &self.header
    }
    pub fn header_mut(&mut self) -> &mut FrameHeader {
        &mut self.header
    }
    pub fn payload(&self) -> &[u8] {
        &bytemuck::cast_slice(&self.storage)[..self.len]
    }
    fn payload_mut(&mut self) -> &mut [u8] {
        let len = self.len;
        &mut bytemuck::cast_slice_mut(&mut self.storage)[..len]
    }

    /// Validated view (see [`FrameView::new`]).
    pub fn view(&self, finite_check: bool) -> Result<FrameView<'_>> {
        FrameView::new(&self.header, self.payload(), finite_check)
    }
}

impl TensorsMut for OwnedFrame {
    fn parts_mut(&mut self) -> (&[TensorEntry], &mut [u8]) {
        let len = self.len;
        let n = (self.header.n_tensors as usize).min(MAX_TENSORS);
        (
            &self.header.tensors[..n],
            &mut bytemuck::cast_slice_mut(&mut self.storage)[..len],
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> OwnedFrame {
        let layout = FrameLayout::new(&[
            TensorSpec::f32("pts", &[6, 2]),
            TensorSpec::u8("img", &[2, 3]),
            TensorSpec::i64("seed", &[1]),
        ])
        .unwrap();
        let mut f = OwnedFrame::with_layout(&layout);
        f.f32_mut("pts").unwrap().copy_from_slice(&[1.5; 12]);
        f.u8_mut("img")
            .unwrap()
            .copy_from_slice(&[1, 2, 3, 4, 5, 6]);
        f.i64_mut("seed").unwrap()[0] = -42;
        f
    }

    #[test]
    fn layout_aligns_every_tensor() {
        let f = sample();
        for e in f.header().entries() {
            assert_eq!(e.offset % TENSOR_ALIGN as u64, 0);
        }
        let v = f.view(true).unwrap();
        assert_eq!(v.f32("pts").unwrap().shape(), &[6, 2]);
        assert_eq!(v.u8("img").unwrap().data, &[1, 2, 3, 4, 5, 6]);
        assert_eq!(v.i64("seed").unwrap().data, &[-42]);
        assert!(matches!(v.f64("pts"), Err(BusError::WrongDType { .. })));
        assert!(matches!(v.f32("nope"), Err(BusError::MissingTensor(_))));
    }

    #[test]
    fn table_pointing_outside_payload_is_rejected() {
        let mut f = sample();
        f.header_mut().tensors[1].offset = 1 << 40;
        assert!(matches!(f.view(false), Err(BusError::InvalidFrame(_))));
        let mut f = sample();
        f.header_mut().tensors[0].len = u64::MAX;
        assert!(matches!(f.view(false), Err(BusError::InvalidFrame(_))));
        let mut f = sample();
        f.header_mut().payload_len = 1 << 30;
        assert!(matches!(f.view(false), Err(BusError::InvalidFrame(_))));
        let mut f = sample();
        f.header_mut().n_tensors = 1000;
        assert!(matches!(f.view(false), Err(BusError::InvalidFrame(_))));
        let mut f = sample();
        f.header_mut().tensors[2].dtype = 77;
        assert!(matches!(f.view(false), Err(BusError::InvalidFrame(_))));
    }

    #[test]
    fn nan_is_rejected_only_when_checking() {
        let mut f = sample();
        f.f32_mut("pts").unwrap()[5] = f32::NAN;
        assert!(f.view(false).is_ok());
        match f.view(true) {
            Err(BusError::NonFinite { tensor, index }) => {
                assert_eq!(tensor, "pts");
                assert_eq!(index, 5);
            }
            other => panic!("expected NonFinite, got {other:?}"),
        }
    }

    #[test]
    fn bad_specs_are_refused() {
        assert!(FrameLayout::new(&[TensorSpec::f32("", &[1])]).is_err());
        assert!(FrameLayout::new(&[TensorSpec::f32("a", &[1, 1, 1, 1, 1])]).is_err());
        assert!(
            FrameLayout::new(&[TensorSpec::f32("a", &[1]), TensorSpec::f32("a", &[1])]).is_err()
        );
        let long = "x".repeat(MAX_NAME + 1);
        assert!(FrameLayout::new(&[TensorSpec::f32(&long, &[1])]).is_err());
    }

    #[test]
    fn wire_round_trip_keeps_bytes() {
        let f = sample();
        let g = OwnedFrame::from_bytes(f.header().as_bytes(), f.payload()).unwrap();
        assert_eq!(g.header(), f.header());
        assert_eq!(g.payload(), f.payload());
        assert_eq!(g.view(true).unwrap().f32("pts").unwrap().data, &[1.5; 12]);
    }
}
