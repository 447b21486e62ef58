//! Binary encoding of one [`Sample`] (little-endian, versioned by the shard header).
//!
//! - Bit planes: dims, then the bit-packed bytes with zero-byte elision (a bitmap of which
//!   bytes are non-zero, then those bytes): occupancy is sparse, so this is ~4x smaller than
//!   plain bit packing and still decodes at memory speed.
//! - Sparse flow: dims, count, then per cell a LEB128 delta of the flat index and (dx, dy) i8.
//! - Vectors: u32 length + raw f32 / u8 / i32.
//! - Future boxes: per agent its size and class, per step validity and an i16-quantised pose.

use crate::features::route::RefRoute;
use crate::features::vectors::{AgentVectors, CrosswalkVectors, LaneVectors};
use crate::features::{BitPlanes, FlowPlanes, FutureBoxes, Sample};

#[derive(Default)]
struct Enc {
    b: Vec<u8>,
}

impl Enc {
    fn u32(&mut self, v: u32) {
        self.b.extend_from_slice(&v.to_le_bytes());
    }
    fn len(&mut self, n: usize) {
        self.u32(n as u32);
    }
    fn varint(&mut self, mut v: u32) {
        while v >= 0x80 {
            self.b.push((v as u8) | 0x80);
            v >>= 7;
        }
        self.b.push(v as u8);
    }
    fn bytes(&mut self, v: &[u8]) {
        self.len(v.len());
        self.b.extend_from_slice(v);
    }
    fn f32s(&mut self, v: &[f32]) {
        self.len(v.len());
        for x in v {
            self.b.extend_from_slice(&x.to_le_bytes());
        }
    }
    fn i32s(&mut self, v: &[i32]) {
        self.len(v.len());
        for x in v {
            self.b.extend_from_slice(&x.to_le_bytes());
        }
    }
    fn bits(&mut self, p: &BitPlanes) {
        self.len(p.planes);
        self.len(p.height);
        self.len(p.width);
        let mut mask = vec![0u8; p.bits.len().div_ceil(8)];
        let mut nz = Vec::new();
        for (i, &b) in p.bits.iter().enumerate() {
            if b != 0 {
                mask[i / 8] |= 1 << (i % 8);
                nz.push(b);
            }
        }
        self.bytes(&mask);
        self.bytes(&nz);
    }
    /// Future boxes: A, F, then per agent length, width (f32), class (u8), and per step the
    /// validity and the pose as i16 codes (see [`FutureBoxes`]).
    fn boxes(&mut self, b: &FutureBoxes) {
        self.len(b.len());
        self.len(b.steps);
        for (a, (size, class)) in b.size.iter().zip(&b.class).enumerate() {
            self.b.extend_from_slice(&size[0].to_le_bytes());
            self.b.extend_from_slice(&size[1].to_le_bytes());
            self.b.push(*class);
            for k in 0..b.steps {
                let i = a * b.steps + k;
                self.b.push(b.valid[i]);
                let p = b.pose[i];
                for c in [
                    FutureBoxes::position_code(p[0]),
                    FutureBoxes::position_code(p[1]),
                    FutureBoxes::heading_code(p[2]),
                ] {
                    self.b.extend_from_slice(&c.to_le_bytes());
                }
            }
        }
    }
    fn flow(&mut self, f: &FlowPlanes) {
        self.len(f.planes);
        self.len(f.height);
        self.len(f.width);
        self.len(f.cells.len());
        let mut prev = 0u32;
        for (&c, d) in f.cells.iter().zip(&f.dxdy) {
            self.varint(c.wrapping_sub(prev));
            prev = c;
            self.b.push(d[0] as u8);
            self.b.push(d[1] as u8);
        }
    }
}

struct Dec<'a> {
    b: &'a [u8],
    pos: usize,
}

type R<T> = Result<T, String>;

impl Dec<'_> {
    fn take(&mut self, n: usize) -> R<&[u8]> {
        let end = self
            .pos
            .checked_add(n)
            .filter(|&e| e <= self.b.len())
            .ok_or_else(|| format!("record truncated at byte {}", self.pos))?;
        let s = &self.b[self.pos..end];
        self.pos = end;
        Ok(s)
    }
    fn u32(&mut self) -> R<u32> {
        let s = self.take(4)?;
        Ok(u32::from_le_bytes([s[0], s[1], s[2], s[3]]))
    }
    fn len(&mut self) -> R<usize> {
        let n = self.u32()? as usize;
        // No field can be longer than the record itself (guards allocations on bad input).
        if n > self.b.len() * 8 + 64 {
            return Err(format!("implausible length {n} at byte {}", self.pos));
        }
        Ok(n)
    }
    fn varint(&mut self) -> R<u32> {
        let mut v = 0u32;
        for shift in (0..35).step_by(7) {
            let b = self.take(1)?[0];
            v |= u32::from(b & 0x7f) << shift;
            if b < 0x80 {
                return Ok(v);
            }
        }
        Err("bad varint".into())
    }
    fn bytes(&mut self) -> R<Vec<u8>> {
        let n = self.len()?;
        Ok(self.take(n)?.to_vec())
    }
    fn f32s(&mut self) -> R<Vec<f32>> {
        let n = self.len()?;
        Ok(self
            .take(n * 4)?
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect())
    }
    fn i32s(&mut self) -> R<Vec<i32>> {
        let n = self.len()?;
        Ok(self
            .take(n * 4)?
            .chunks_exact(4)
            .map(|c| i32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect())
    }
    fn bits(&mut self) -> R<BitPlanes> {
        let (planes, height, width) = (self.len()?, self.len()?, self.len()?);
        let n = planes
            .checked_mul(height)
            .and_then(|v| v.checked_mul(width))
            .ok_or("grid size overflow")?
            .div_ceil(8);
        let mask = self.bytes()?;
        let nz = self.bytes()?;
        if mask.len() != n.div_ceil(8) {
            return Err(format!(
                "bit-plane mask has {} bytes, expected {}",
                mask.len(),
                n.div_ceil(8)
            ));
        }
        let mut bits = vec![0u8; n];
        let mut it = nz.iter();
        for (i, b) in bits.iter_mut().enumerate() {
            if mask[i / 8] >> (i % 8) & 1 == 1 {
                *b = *it.next().ok_or("bit-plane data shorter than its mask")?;
            }
        }
        Ok(BitPlanes { planes, height, width, bits })
    }
    fn boxes(&mut self) -> R<FutureBoxes> {
        let (n, steps) = (self.len()?, self.len()?);
        let cells = n.checked_mul(steps).ok_or("future boxes overflow")?;
        if cells.checked_mul(7).is_none_or(|b| b > self.b.len() - self.pos) {
            return Err(format!("{n} x {steps} future boxes do not fit in the record"));
        }
        let mut b = FutureBoxes { steps, ..FutureBoxes::default() };
        for _ in 0..n {
            let f = self.take(9)?;
            let l = f32::from_le_bytes([f[0], f[1], f[2], f[3]]);
            let w = f32::from_le_bytes([f[4], f[5], f[6], f[7]]);
            b.size.push([l, w]);
            b.class.push(f[8]);
            for _ in 0..steps {
                let c = self.take(7)?;
                let code = |i: usize| i16::from_le_bytes([c[i], c[i + 1]]);
                b.valid.push(c[0]);
                b.pose.push([
                    FutureBoxes::position_of(code(1)),
                    FutureBoxes::position_of(code(3)),
                    FutureBoxes::heading_of(code(5)),
                ]);
            }
        }
        Ok(b)
    }
    fn flow(&mut self) -> R<FlowPlanes> {
        let (planes, height, width, n) = (self.len()?, self.len()?, self.len()?, self.len()?);
        let mut f = FlowPlanes {
            planes,
            height,
            width,
            cells: Vec::with_capacity(n),
            dxdy: Vec::with_capacity(n),
        };
        let mut prev = 0u32;
        for _ in 0..n {
            prev = prev.wrapping_add(self.varint()?);
            let d = self.take(2)?;
            f.cells.push(prev);
            f.dxdy.push([d[0] as i8, d[1] as i8]);
        }
        Ok(f)
    }
}

/// Encodes a sample.
pub fn encode_sample(s: &Sample) -> Vec<u8> {
    let mut e = Enc::default();
    e.bytes(s.scenario_id.as_bytes());
    e.u32(s.anchor_step);
    for b in [
        &s.history,
        &s.history_ego,
        &s.roadgraph,
        &s.observed,
        &s.occluded,
        &s.flow_origin,
        &s.ego_future_mask,
    ] {
        e.bits(b);
    }
    e.flow(&s.history_flow);
    e.flow(&s.flow);
    let a = &s.agents;
    e.f32s(&a.states);
    e.bytes(&a.valid);
    e.bytes(&a.types);
    e.f32s(&a.size);
    e.i32s(&a.track);
    e.f32s(&s.lanes.points);
    e.bytes(&s.lanes.valid);
    e.f32s(&s.crosswalks.points);
    e.bytes(&s.crosswalks.valid);
    e.f32s(&s.ego_future);
    e.bytes(&s.ego_future_valid);
    e.boxes(&s.future_boxes);
    let r = &s.route;
    e.f32s(&[r.spacing_m]);
    e.u32(r.ego_index);
    e.u32(r.red_light_station.unwrap_or(u32::MAX));
    for v in [&r.x, &r.y, &r.yaw, &r.curvature, &r.speed_limit] {
        e.f32s(v);
    }
    e.bytes(&r.crosswalk);
    e.b
}

/// The scenario id of an encoded sample (its first field), without decoding the rest.
pub fn decode_scenario_id(bytes: &[u8]) -> Result<String, String> {
    let mut d = Dec { b: bytes, pos: 0 };
    String::from_utf8(d.bytes()?).map_err(|_| "scenario id is not UTF-8".into())
}

/// Decodes a sample written by [`encode_sample`].
pub fn decode_sample(bytes: &[u8]) -> Result<Sample, String> {
    let mut d = Dec { b: bytes, pos: 0 };
    let scenario_id = String::from_utf8(d.bytes()?).map_err(|_| "scenario id is not UTF-8")?;
    let anchor_step = d.u32()?;
    let (history, history_ego, roadgraph) = (d.bits()?, d.bits()?, d.bits()?);
    let (observed, occluded, flow_origin, ego_future_mask) =
        (d.bits()?, d.bits()?, d.bits()?, d.bits()?);
    let (history_flow, flow) = (d.flow()?, d.flow()?);
    let agents = AgentVectors {
        states: d.f32s()?,
        valid: d.bytes()?,
        types: d.bytes()?,
        size: d.f32s()?,
        track: d.i32s()?,
    };
    let lanes = LaneVectors { points: d.f32s()?, valid: d.bytes()? };
    let crosswalks = CrosswalkVectors { points: d.f32s()?, valid: d.bytes()? };
    let (ego_future, ego_future_valid) = (d.f32s()?, d.bytes()?);
    let future_boxes = d.boxes()?;
    let spacing_m = *d.f32s()?.first().ok_or("missing route spacing")?;
    let ego_index = d.u32()?;
    let red = d.u32()?;
    let route = RefRoute {
        spacing_m,
        ego_index,
        red_light_station: (red != u32::MAX).then_some(red),
        x: d.f32s()?,
        y: d.f32s()?,
        yaw: d.f32s()?,
        curvature: d.f32s()?,
        speed_limit: d.f32s()?,
        crosswalk: d.bytes()?,
    };
    if d.pos != bytes.len() {
        return Err(format!("{} trailing bytes after the sample", bytes.len() - d.pos));
    }
    Ok(Sample {
        scenario_id,
        anchor_step,
        history,
        history_ego,
        history_flow,
        roadgraph,
        agents,
        lanes,
        crosswalks,
        observed,
        occluded,
        flow_origin,
        flow,
        ego_future_mask,
        ego_future,
        ego_future_valid,
        future_boxes,
        route,
    })
}
