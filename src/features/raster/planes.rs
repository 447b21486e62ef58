//! Compact grid containers: bit-packed binary planes and sparse i8 flow.

use serde::{Deserialize, Serialize};

/// A stack of binary `height × width` planes, bit-packed (bit i of the stack = byte i / 8,
/// bit i % 8, LSB first; i = (plane·H + row)·W + col).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
pub struct BitPlanes {
    /// Number of planes.
    pub planes: usize,
    /// Rows.
    pub height: usize,
    /// Columns.
    pub width: usize,
    /// ceil(planes·H·W / 8) bytes.
    pub bits: Vec<u8>,
}

impl BitPlanes {
    /// All zeros.
    pub fn new(planes: usize, height: usize, width: usize) -> Self {
        Self { planes, height, width, bits: vec![0; (planes * height * width).div_ceil(8)] }
    }

    /// Cells per plane.
    pub fn plane_len(&self) -> usize {
        self.height * self.width
    }

    /// Bit at (plane, row, col); false outside.
    pub fn get(&self, plane: usize, row: usize, col: usize) -> bool {
        if plane >= self.planes || row >= self.height || col >= self.width {
            return false;
        }
        let i = (plane * self.height + row) * self.width + col;
        self.bits[i / 8] >> (i % 8) & 1 == 1
    }

    /// Sets the bit at (plane, row, col); ignores out-of-range indices.
    pub fn set(&mut self, plane: usize, row: usize, col: usize) {
        if plane >= self.planes || row >= self.height || col >= self.width {
            return;
        }
        let i = (plane * self.height + row) * self.width + col;
        self.bits[i / 8] |= 1 << (i % 8);
    }

    /// ORs a dense 0/1 plane (`H·W` bytes, non-zero = set) into `plane`.
    pub fn or_dense(&mut self, plane: usize, dense: &[u8]) {
        let base = plane * self.plane_len();
        for (j, &d) in dense.iter().enumerate().take(self.plane_len()) {
            if d != 0 {
                let i = base + j;
                self.bits[i / 8] |= 1 << (i % 8);
            }
        }
    }

    /// One plane as dense 0/1 bytes.
    pub fn plane_u8(&self, plane: usize) -> Vec<u8> {
        let n = self.plane_len();
        let base = plane * n;
        (0..n).map(|j| self.bits[(base + j) / 8] >> ((base + j) % 8) & 1).collect()
    }

    /// All planes as dense 0/1 bytes, `[planes][H][W]`.
    pub fn to_u8(&self) -> Vec<u8> {
        let n = self.planes * self.plane_len();
        (0..n).map(|i| self.bits[i / 8] >> (i % 8) & 1).collect()
    }

    /// All planes as 0.0/1.0, `[planes][H][W]` (network input layout).
    pub fn to_f32(&self) -> Vec<f32> {
        self.to_u8().into_iter().map(f32::from).collect()
    }

    /// Set cells in `plane`.
    pub fn count(&self, plane: usize) -> usize {
        self.plane_u8(plane).iter().filter(|&&b| b != 0).count()
    }

    /// Planes `[first, first + n)` as a new stack.
    pub fn slice(&self, first: usize, n: usize) -> Self {
        let mut out = Self::new(n, self.height, self.width);
        for p in 0..n.min(self.planes.saturating_sub(first)) {
            out.or_dense(p, &self.plane_u8(first + p));
        }
        out
    }
}

/// Sparse flow `[planes][H][W][2]` quantised to i8 grid cells (round half to even, clamped
/// to ±127): only non-zero cells are stored, sorted by index i = plane·H·W + row·W + col.
/// i8 keeps the cache small (the published code stores int8 too, but truncates).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
pub struct FlowPlanes {
    /// Number of planes.
    pub planes: usize,
    /// Rows.
    pub height: usize,
    /// Columns.
    pub width: usize,
    /// Flat cell index of each stored cell, ascending.
    pub cells: Vec<u32>,
    /// (dx, dy) of each stored cell, cells.
    pub dxdy: Vec<[i8; 2]>,
}

fn quantise(v: f32) -> i8 {
    v.round_ties_even().clamp(-127.0, 127.0) as i8
}

impl FlowPlanes {
    /// From dense `[planes][H][W][2]` f32.
    pub fn from_dense(planes: usize, height: usize, width: usize, dense: &[f32]) -> Self {
        let mut out = Self { planes, height, width, cells: Vec::new(), dxdy: Vec::new() };
        for (i, d) in dense.chunks_exact(2).enumerate().take(planes * height * width) {
            let q = [quantise(d[0]), quantise(d[1])];
            if q != [0, 0] {
                out.cells.push(i as u32);
                out.dxdy.push(q);
            }
        }
        out
    }

    /// Back to dense `[planes][H][W][2]` f32.
    pub fn to_dense(&self) -> Vec<f32> {
        let mut d = vec![0.0; self.planes * self.height * self.width * 2];
        for (&c, q) in self.cells.iter().zip(&self.dxdy) {
            let i = c as usize * 2;
            if i + 1 < d.len() {
                d[i] = f32::from(q[0]);
                d[i + 1] = f32::from(q[1]);
            }
        }
        d
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bits_round_trip() {
        let mut b = BitPlanes::new(2, 3, 5);
        b.set(1, 2, 4);
        b.set(0, 0, 0);
        assert!(b.get(1, 2, 4) && b.get(0, 0, 0) && !b.get(1, 2, 3));
        let d = b.to_u8();
        assert_eq!(d.iter().filter(|&&x| x == 1).count(), 2);
        assert_eq!(d[15 + 2 * 5 + 4], 1);
        assert_eq!(b.slice(1, 1).count(0), 1);
    }

    #[test]
    fn flow_quantises_half_to_even() {
        let dense = [2.5, -0.4, 0.0, 0.0, -3.5, 300.0];
        let f = FlowPlanes::from_dense(1, 1, 3, &dense);
        assert_eq!(f.cells, vec![0, 2]);
        assert_eq!(f.dxdy, vec![[2, 0], [-4, 127]]);
    }
}
