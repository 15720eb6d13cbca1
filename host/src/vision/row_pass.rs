//! The row pass behind the eight spatial focus measures (a "sweep" in zfocus is a
//! calibration's z-sweep, not this): one pass down the rows with a three-row window (row
//! above, row, row below) that collects every sum the definitions in
//! `../shared/spec/focus-measures.md` need, exactly, as integers ([`Sums`]). [`super::focus`] turns them into the measures.
//!
//! Per row `y`, the row goes into the histogram, and one loop over its centres
//! `x = 1..=W-2` computes the horizontal halves of the separable Sobel kernels,
//! `S = I(x-1) + 2I(x) + I(x+1)` and `D = I(x+1) - I(x-1)` (kept for the last
//! three rows), and the row's Brenner (`sum D^2`) and Vollath terms. Then for the
//! centre row `y - 1` one loop computes, from its own and its neighbours' `S`
//! and `D`, `h = 2I - I(x-1,y) - I(x+1,y) = 4I - S` and
//! `v = 2I - I(x,y-1) - I(x,y+1)` (so `L = -(h + v)` and the modified Laplacian
//! is `|h| + |v|`), `Gx = D(y-1) + 2D(y) + D(y+1)` and `Gy = S(y+1) - S(y-1)`.
//! Sums that need no stencil come cheaper: `sum I` and `sum I^2` of an 8-bit
//! view from its histogram, and `sum L` by telescoping (a sum of second
//! differences is a difference of first differences at the ends: `O(W + H)`
//! work, see [`laplacian_sum`]). The 16-bit pass does the same in one loop per
//! centre row, from the nine neighbours.
//!
//! Speed: where the CPU has AVX2 (and the view is at least 34 pixels wide),
//! the 8-bit pass is [`avx2`], written with explicit intrinsics through
//! `pulp`'s safe wrappers: 32 centres per step in `i16` lanes, squares summed by
//! `pmaddwd` into `i32` lanes that spill into `i64` before they could overflow,
//! and the histogram counted in the same loop. For 256 x 256 on the development
//! machine (AMD EPYC, one core) that is 25-28 us at best and 27-29 us median
//! (`benches/focus.rs`; OpenCV on one thread, `scripts/peer-focus.py`: 165 us
//! best, 175 us median), against 70-110 us before issue 4. Of that, the
//! histogram alone takes 17 us, at the floor of one scalar read-modify-write
//! per pixel whatever the table layout (see [`Histogram`]); the vector half
//! alone takes 17-18 us, and the two overlap only in part. So issue 23's
//! 25 us needs the vector half to do less work, not a faster histogram.
//! Elsewhere the portable pass below runs: its centre loop does all its
//! arithmetic in `i16` (every value fits: `|h|, |v| <= 510`,
//! `|L|, |Gx|, |Gy| <= 1020`) and accumulates products into `i32`, each sum
//! staying in `i32` for [`CHUNK`] pixels, then moving to `i64`/`i128`. It is
//! compiled twice, for baseline x86-64 (SSE2) and for AVX2, and
//! `pulp::Arch::dispatch` does the feature check and the `#[target_feature]`
//! call, so this crate keeps `forbid(unsafe_code)`; the 16-bit pass runs the
//! same way. All paths give identical integer sums (the tests compare each with
//! the pixel-by-pixel definition).
//!
//! This module owns the sums only; it knows no measure names and no floats.

use super::image::Rows;

/// Pixels per `i32` chunk of the 8-bit centre loop: the largest per-pixel term,
/// Tenengrad's `Gx^2 + Gy^2 <= 2 * 1020^2`, times 1024 is below `i32::MAX`.
pub(crate) const CHUNK: usize = 1024;

/// Exact integer sums over one view, in the spec's terms (`N` pixels, interior
/// `1 <= x <= W-2`, `1 <= y <= H-2`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct Sums {
    /// Width, pixels (at least 3).
    pub(crate) width: usize,
    /// Height, pixels (at least 3).
    pub(crate) height: usize,
    /// The 256-bin histogram (`u8`: the value; `u16`: `v >> 8`).
    pub(crate) hist: [u64; 256],
    /// `sum I`, all pixels.
    pub(crate) sum: u128,
    /// `sum I^2`, all pixels.
    pub(crate) sum_sq: u128,
    /// `sum (I(x+2,y) - I(x,y))^2`, `x <= W-3`, all rows.
    pub(crate) brenner: u128,
    /// `sum_{x<=W-2} I(x)I(x+1) - sum_{x<=W-3} I(x)I(x+2)`, all rows.
    pub(crate) vollath: i128,
    /// `sum L` over the interior.
    pub(crate) lap: i128,
    /// `sum L^2` over the interior.
    pub(crate) lap_sq: u128,
    /// `sum |h| + |v|` (the modified Laplacian) over the interior.
    pub(crate) modlap: u128,
    /// `sum Gx^2 + Gy^2` over the interior.
    pub(crate) teng: u128,
}

impl Sums {
    fn new(width: usize, height: usize) -> Self {
        Sums {
            width,
            height,
            hist: [0; 256],
            sum: 0,
            sum_sq: 0,
            brenner: 0,
            vollath: 0,
            lap: 0,
            lap_sq: 0,
            modlap: 0,
            teng: 0,
        }
    }
}

/// All sums of an 8-bit view (`W, H >= 3`).
pub(crate) fn row_pass_u8(rows: &Rows<u8>) -> Sums {
    #[cfg(target_arch = "x86_64")]
    if rows.width >= avx2::BLOCK + 2 {
        if let Some(simd) = pulp::x86::V3::try_new() {
            return avx2::row_pass_u8(simd, rows);
        }
    }
    pulp::Arch::new().dispatch(RowPass(rows))
}

/// All sums of a 16-bit view (`W, H >= 3`).
pub(crate) fn row_pass_u16(rows: &Rows<u16>) -> Sums {
    pulp::Arch::new().dispatch(RowPass(rows))
}

/// A row pass as a `pulp` operation: `with_simd` runs inside the function compiled
/// for the detected instruction set, and everything it calls is
/// `#[inline(always)]` so that it is compiled there too (a named type rather
/// than a closure, whose inlining across codegen units is not guaranteed).
struct RowPass<'r, 'a, T>(&'r Rows<'a, T>);

impl pulp::WithSimd for RowPass<'_, '_, u8> {
    type Output = Sums;

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _simd: S) -> Sums {
        row_pass_u8_inline(self.0)
    }
}

impl pulp::WithSimd for RowPass<'_, '_, u16> {
    type Output = Sums;

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _simd: S) -> Sums {
        row_pass_u16_inline(self.0)
    }
}

/// The 256-bin histogram alone (the spec's `entropy` bins).
pub(crate) fn histogram_u8(rows: &Rows<u8>) -> [u64; 256] {
    let mut hist = Histogram::new();
    (0..rows.height).for_each(|y| hist.add_u8(rows.row(y)));
    hist.finish()
}

/// The 256-bin histogram of a 16-bit view (bins `v >> 8`).
pub(crate) fn histogram_u16(rows: &Rows<u16>) -> [u64; 256] {
    let mut hist = Histogram::new();
    (0..rows.height).for_each(|y| hist.add_u16(rows.row(y)));
    hist.finish()
}

#[inline(always)]
fn row_pass_u8_inline(rows: &Rows<u8>) -> Sums {
    let (w, h) = (rows.width, rows.height);
    let mut s = Sums::new(w, h);
    let mut hist = Histogram::new();
    // The horizontal Sobel terms of the last three rows (a ring), centres 1..=W-2.
    let n = w - 2;
    let mut smooth = vec![0i16; 3 * n];
    let mut diff = vec![0i16; 3 * n];
    for y in 0..h {
        let row = rows.row(y);
        hist.add_u8(row);
        let k = y % 3;
        horizontal_u8(
            row,
            &mut smooth[k * n..(k + 1) * n],
            &mut diff[k * n..(k + 1) * n],
            &mut s,
        );
        if y >= 2 {
            // Row y - 1 is now a centre row: rows y - 2, y - 1, y are in the ring.
            let ring = |r: usize| (r % 3) * n..(r % 3 + 1) * n;
            let (a, b, c) = (ring(y - 2), ring(y - 1), ring(y));
            centre_row_u8(
                [rows.row(y - 2), rows.row(y - 1), row],
                [&smooth[a.clone()], &smooth[b.clone()], &smooth[c.clone()]],
                [&diff[a], &diff[b], &diff[c]],
                &mut s,
            );
        }
    }
    s.hist = hist.finish();
    moments_from_histogram(&mut s);
    s.lap = laplacian_sum(rows);
    s
}

/// `sum I` and `sum I^2` of an 8-bit view from its histogram (the bin is the
/// value), exactly.
fn moments_from_histogram(s: &mut Sums) {
    for (v, &c) in s.hist.iter().enumerate() {
        let (v, c) = (v as u128, u128::from(c));
        s.sum += v * c;
        s.sum_sq += v * v * c;
    }
}

#[inline(always)]
fn row_pass_u16_inline(rows: &Rows<u16>) -> Sums {
    let (w, h) = (rows.width, rows.height);
    let mut s = Sums::new(w, h);
    let mut hist = Histogram::new();
    for y in 0..h {
        let mid = rows.row(y);
        hist.add_u16(mid);
        // A row's sum of squares is below 2^32 * W: u64 for any real width.
        let (sum, sum_sq) = mid.iter().fold((0u64, 0u64), |(a, b), &v| {
            let v = u64::from(v);
            (a + v, b + v * v)
        });
        s.sum += u128::from(sum);
        s.sum_sq += u128::from(sum_sq);
        if y == 0 || y + 1 == h {
            edge_row(mid, &mut s);
        } else {
            centre_row_u16(rows.row(y - 1), mid, rows.row(y + 1), &mut s);
        }
    }
    s.hist = hist.finish();
    s.lap = laplacian_sum(rows);
    s
}

/// Eight interleaved histograms of `u32` counts: consecutive pixels go to
/// different tables, so a run of equal values is not one chain of dependent
/// read-modify-writes. Merged into `u64` before any table could overflow.
///
/// Measured for issue 23 (256 x 256, alone): two tables 22 us, four, eight or
/// `u16` counts 16-18 us, sixteen 22-23 us, bytes taken from 64-bit words
/// instead of loaded one by one 17-19 us, and plain increments of consecutive
/// addresses (no histogram at all) 17-18 us: the count is bound by the
/// machine's rate of read-modify-writes, about one per cycle, not by the
/// layout. A table of pixel pairs (65536 `u16` bins, one increment per two
/// pixels) took 39 us with its reduction, and a flat frame would make its
/// increments one dependent chain.
struct Histogram {
    counts: [[u32; 256]; 8],
    total: [u64; 256],
    /// Pixels counted into `counts` since the last merge.
    pending: usize,
}

impl Histogram {
    #[inline(always)]
    fn new() -> Self {
        Histogram {
            counts: [[0; 256]; 8],
            total: [0; 256],
            pending: 0,
        }
    }

    #[inline(always)]
    fn make_room(&mut self, n: usize) {
        if self.pending + n > u32::MAX as usize {
            self.merge();
        }
        self.pending += n;
    }

    #[inline(always)]
    fn add_u8(&mut self, row: &[u8]) {
        self.make_room(row.len());
        self.count_u8(row);
    }

    /// Counts `row` (room made by the caller).
    #[inline(always)]
    fn count_u8(&mut self, row: &[u8]) {
        let c = &mut self.counts;
        let mut octets = row.chunks_exact(8);
        for o in &mut octets {
            for (table, &v) in c.iter_mut().zip(o) {
                table[usize::from(v)] += 1;
            }
        }
        for &v in octets.remainder() {
            c[0][usize::from(v)] += 1;
        }
    }

    /// Counts one block of 32 pixels (room made by the caller).
    #[inline(always)]
    fn count_block(&mut self, bytes: &[u8; 32]) {
        for (j, &v) in bytes.iter().enumerate() {
            self.counts[j % 8][usize::from(v)] += 1;
        }
    }

    #[inline(always)]
    fn add_u16(&mut self, row: &[u16]) {
        self.make_room(row.len());
        let c = &mut self.counts;
        let mut octets = row.chunks_exact(8);
        for o in &mut octets {
            for (table, &v) in c.iter_mut().zip(o) {
                table[usize::from(v >> 8)] += 1;
            }
        }
        for &v in octets.remainder() {
            c[0][usize::from(v >> 8)] += 1;
        }
    }

    fn merge(&mut self) {
        for table in &mut self.counts {
            for (t, c) in self.total.iter_mut().zip(table.iter_mut()) {
                *t += u64::from(*c);
                *c = 0;
            }
        }
        self.pending = 0;
    }

    fn finish(mut self) -> [u64; 256] {
        self.merge();
        self.total
    }
}

/// The 8-bit pass with explicit AVX2 intrinsics (its own file: the blocks, the lanes and
/// the spills).
#[cfg(target_arch = "x86_64")]
mod avx2;

/// Brenner and Vollath F4 terms of a row with no rows around it (the first and
/// the last), scalar: two rows per frame.
fn edge_row<T: Copy + Into<i64>>(row: &[T], s: &mut Sums) {
    let w = row.len();
    let (mut br, mut vo) = (0i64, 0i64);
    for x in 0..w - 2 {
        let (a, b, c): (i64, i64, i64) = (row[x].into(), row[x + 1].into(), row[x + 2].into());
        br += (c - a) * (c - a);
        vo += a * (b - c);
    }
    let (a, b): (i64, i64) = (row[w - 2].into(), row[w - 1].into());
    vo += a * b;
    s.brenner += br as u128;
    s.vollath += i128::from(vo);
}

/// `sum L` over the interior, by telescoping. Along a row,
/// `sum_{x=1}^{W-2} (I(x-1) - 2I(x) + I(x+1)) = I(0) - I(1) - I(W-2) + I(W-1)`,
/// and the same down a column, so only the two outermost rows and columns count.
pub(crate) fn laplacian_sum<T: Copy + Into<i64>>(rows: &Rows<T>) -> i128 {
    let (w, h) = (rows.width, rows.height);
    // Along the rows: the two outermost columns of each interior row.
    let ends = |y: usize| -> i128 {
        let r = rows.row(y);
        let p = |x: usize| -> i64 { r[x].into() };
        i128::from(p(0) - p(1) - p(w - 2) + p(w - 1))
    };
    // Down the columns: the interior of the two outermost rows at each end.
    let inner = |y: usize| -> i128 {
        let sum: i64 = rows.row(y)[1..w - 1].iter().map(|&v| v.into()).sum();
        i128::from(sum)
    };
    (1..h - 1).map(ends).sum::<i128>() + inner(0) - inner(1) - inner(h - 2) + inner(h - 1)
}

/// One 8-bit row's horizontal terms at the centres `x = 1..=W-2`: the Sobel
/// smoothing `S = I(x-1) + 2I(x) + I(x+1)` and difference `D = I(x+1) - I(x-1)`
/// (into `smooth` and `diff`, `W - 2` long), and the row's Brenner (`sum D^2`)
/// and Vollath F4 (`sum I(x-1) (I(x) - I(x+1))` plus `I(W-2) I(W-1)`) sums.
#[inline(always)]
fn horizontal_u8(row: &[u8], smooth: &mut [i16], diff: &mut [i16], s: &mut Sums) {
    let n = row.len() - 2;
    let (l, c, r) = (&row[..n], &row[1..n + 1], &row[2..n + 2]);
    let (smooth, diff) = (&mut smooth[..n], &mut diff[..n]);
    for i in 0..n {
        let (l, c, r) = (i16::from(l[i]), i16::from(c[i]), i16::from(r[i]));
        smooth[i] = l + c + c + r;
        diff[i] = r - l;
    }
    // Plain dot products (each on its own loop: the shape LLVM turns into
    // `pmaddwd`), in chunks that keep them within i32 (each term <= 255^2).
    let mut lo = 0;
    while lo < n {
        let hi = (lo + CHUNK).min(n);
        let brenner: i32 = diff[lo..hi]
            .iter()
            .map(|&d| i32::from(d) * i32::from(d))
            .sum();
        let vollath: i32 = l[lo..hi]
            .iter()
            .zip(&c[lo..hi])
            .zip(&r[lo..hi])
            .map(|((&l, &c), &r)| i32::from(l) * (i32::from(c) - i32::from(r)))
            .sum();
        s.brenner += brenner as u128;
        s.vollath += i128::from(vollath);
        lo = hi;
    }
    let w = row.len();
    s.vollath += i128::from(i32::from(row[w - 2]) * i32::from(row[w - 1]));
}

/// The stencil sums of the centre row of `rows` (above, centre, below; `W` long)
/// from the three rows' horizontal terms (`W - 2` long): with `h = 4I - S` (the
/// horizontal second difference), `v = 2I - I(y-1) - I(y+1)`,
/// `Gx = D(y-1) + 2D(y) + D(y+1)` and `Gy = S(y+1) - S(y-1)` (the Sobel kernels
/// are separable), the sums of `(h + v)^2` (`= L^2`), `Gx^2 + Gy^2` and
/// `|h| + |v|`.
#[inline(always)]
fn centre_row_u8(rows: [&[u8]; 3], smooth: [&[i16]; 3], diff: [&[i16]; 3], s: &mut Sums) {
    let n = rows[1].len() - 2;
    let mut lo = 0;
    while lo < n {
        let hi = (lo + CHUNK).min(n);
        let c = centre_chunk_u8(
            rows.map(|r| &r[lo + 1..hi + 1]),
            smooth.map(|r| &r[lo..hi]),
            diff.map(|r| &r[lo..hi]),
        );
        s.lap_sq += c.lap_sq as u128;
        s.teng += c.teng as u128;
        s.modlap += c.modlap as u128;
        lo = hi;
    }
}

/// Sums of one chunk of centres, each within `i32` (see [`CHUNK`]).
#[derive(Debug, Clone, Copy)]
struct ChunkSums {
    lap_sq: i32,
    teng: i32,
    modlap: i32,
}

/// The centre loop over equal-length slices (`<= CHUNK`): the pixels at the
/// centres of the rows above, at and below, and the three rows' `S` and `D`.
#[inline(always)]
fn centre_chunk_u8(px: [&[u8]; 3], smooth: [&[i16]; 3], diff: [&[i16]; 3]) -> ChunkSums {
    let len = px[1].len();
    // Equal lengths, stated once: no bounds checks in the loop.
    let [uc, mc, dc] = px.map(|r| &r[..len]);
    let [su, sm, sd] = smooth.map(|r| &r[..len]);
    let [du, dm, dd] = diff.map(|r| &r[..len]);
    let (mut lap_sq, mut teng, mut modlap) = (0i32, 0i32, 0i32);
    for i in 0..len {
        let (uc, mc, dc) = (i16::from(uc[i]), i16::from(mc[i]), i16::from(dc[i]));
        // All in i16: |h|, |v| <= 510, |L|, |Gx|, |Gy| <= 1020.
        let h = 4 * mc - sm[i];
        let v = mc + mc - uc - dc;
        // -L; only its square is summed here (sum L is telescoped).
        let l = h + v;
        let gx = du[i] + dm[i] + dm[i] + dd[i];
        let gy = sd[i] - su[i];
        // Each product's operands are used by it alone: the shape LLVM turns into
        // `pmaddwd` (a value that is also summed plainly defeats it).
        lap_sq += i32::from(l) * i32::from(l);
        teng += i32::from(gx) * i32::from(gx) + i32::from(gy) * i32::from(gy);
        modlap += i32::from(h.abs() + v.abs());
    }
    ChunkSums {
        lap_sq,
        teng,
        modlap,
    }
}

/// The stencil sums of centre row `m` of a 16-bit view: `i32` arithmetic
/// (`|L|, |Gx|, |Gy| <= 4 * 65535`), `i64` products and row sums.
#[inline(always)]
fn centre_row_u16(u: &[u16], m: &[u16], d: &[u16], s: &mut Sums) {
    let len = m.len() - 2;
    let (ul, uc, ur) = (&u[..len], &u[1..len + 1], &u[2..len + 2]);
    let (ml, mc, mr) = (&m[..len], &m[1..len + 1], &m[2..len + 2]);
    let (dl, dc, dr) = (&d[..len], &d[1..len + 1], &d[2..len + 2]);
    let (mut lap_sq, mut teng, mut brenner, mut vollath, mut modlap) = (0i64, 0, 0, 0, 0);
    for i in 0..len {
        let (ul, uc, ur) = (i32::from(ul[i]), i32::from(uc[i]), i32::from(ur[i]));
        let (ml, mc, mr) = (i32::from(ml[i]), i32::from(mc[i]), i32::from(mr[i]));
        let (dl, dc, dr) = (i32::from(dl[i]), i32::from(dc[i]), i32::from(dr[i]));
        let mc2 = mc + mc;
        let h = mc2 - ml - mr;
        let v = mc2 - uc - dc;
        let l = h + v;
        let dm = mr - ml;
        let gx = (ur - ul) + dm + dm + (dr - dl);
        let gy = (dl + dc + dc + dr) - (ul + uc + uc + ur);
        let dv = mc - mr;
        lap_sq += i64::from(l) * i64::from(l);
        teng += i64::from(gx) * i64::from(gx) + i64::from(gy) * i64::from(gy);
        brenner += i64::from(dm) * i64::from(dm);
        vollath += i64::from(ml) * i64::from(dv);
        modlap += i64::from(h.abs() + v.abs());
    }
    let w = m.len();
    vollath += i64::from(m[w - 2]) * i64::from(m[w - 1]);
    s.lap_sq += lap_sq as u128;
    s.teng += teng as u128;
    s.brenner += brenner as u128;
    s.vollath += i128::from(vollath);
    s.modlap += modlap as u128;
}

/// The sums straight from the definitions, pixel by pixel in `i64`: the oracle
/// the fast passes are tested against.
#[cfg(test)]
pub(crate) fn reference_sums<T: Copy + Into<i64>>(
    rows: &Rows<T>,
    bin: impl Fn(T) -> usize,
) -> Sums {
    let (w, h) = (rows.width, rows.height);
    let mut s = Sums::new(w, h);
    let p = |x: usize, y: usize| -> i64 { rows.row(y)[x].into() };
    for y in 0..h {
        for x in 0..w {
            s.hist[bin(rows.row(y)[x])] += 1;
            s.sum += p(x, y) as u128;
            s.sum_sq += (p(x, y) * p(x, y)) as u128;
        }
        for x in 0..w - 2 {
            s.brenner += ((p(x + 2, y) - p(x, y)).pow(2)) as u128;
        }
        for x in 0..w - 1 {
            s.vollath += i128::from(p(x, y) * p(x + 1, y));
        }
        for x in 0..w - 2 {
            s.vollath -= i128::from(p(x, y) * p(x + 2, y));
        }
    }
    for y in 1..h - 1 {
        for x in 1..w - 1 {
            let l = p(x - 1, y) + p(x + 1, y) + p(x, y - 1) + p(x, y + 1) - 4 * p(x, y);
            s.lap += i128::from(l);
            s.lap_sq += (l * l) as u128;
            let ml = (2 * p(x, y) - p(x - 1, y) - p(x + 1, y)).abs()
                + (2 * p(x, y) - p(x, y - 1) - p(x, y + 1)).abs();
            s.modlap += ml as u128;
            let gx = (p(x + 1, y - 1) - p(x - 1, y - 1))
                + 2 * (p(x + 1, y) - p(x - 1, y))
                + (p(x + 1, y + 1) - p(x - 1, y + 1));
            let gy = (p(x - 1, y + 1) + 2 * p(x, y + 1) + p(x + 1, y + 1))
                - (p(x - 1, y - 1) + 2 * p(x, y - 1) + p(x + 1, y - 1));
            s.teng += (gx * gx + gy * gy) as u128;
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vision::image::{GrayImage, RowsView};
    use crate::vision::test_images::{random_u16, random_u8};
    use proptest::prelude::*;

    /// The dispatched pass (AVX2 where the CPU has it) and the reference; also
    /// checks the copy compiled for baseline x86-64, called directly.
    fn sums_u8(w: usize, h: usize, px: &[u8]) -> (Sums, Sums) {
        let img = GrayImage::new_u8(w, h, px).unwrap();
        let RowsView::U8(rows) = img.rows() else {
            unreachable!()
        };
        let fast = row_pass_u8(&rows);
        assert_eq!(
            fast,
            row_pass_u8_inline(&rows),
            "dispatched and baseline copies"
        );
        (fast, reference_sums(&rows, usize::from))
    }

    fn sums_u16(w: usize, h: usize, px: &[u16]) -> (Sums, Sums) {
        let img = GrayImage::new_u16(w, h, px).unwrap();
        let RowsView::U16(rows) = img.rows() else {
            unreachable!()
        };
        let fast = row_pass_u16(&rows);
        assert_eq!(
            fast,
            row_pass_u16_inline(&rows),
            "dispatched and baseline copies"
        );
        (fast, reference_sums(&rows, |v| usize::from(v >> 8)))
    }

    #[test]
    fn extreme_8_bit_images_longer_than_a_chunk() {
        // 0/255 patterns push every term to its bound: a checkerboard (|L| = 1020),
        // stripes two wide (Brenner, Vollath), steps (Sobel |Gx| = 1020).
        let (w, h) = (2 * CHUNK + 37, 5);
        let patterns: [fn(usize, usize) -> bool; 5] = [
            |x, y| (x + y) % 2 == 0,
            |x, _| (x / 2) % 2 == 0,
            |x, _| x % (CHUNK + 3) > 500,
            |x, y| (x % 7 + y) % 3 == 0,
            |x, y| x < 3 || y == 2,
        ];
        for p in patterns {
            let px: Vec<u8> = (0..w * h)
                .map(|i| if p(i % w, i / w) { 255 } else { 0 })
                .collect();
            let (fast, reference) = sums_u8(w, h, &px);
            assert_eq!(fast, reference);
        }
    }

    #[test]
    fn extreme_8_bit_images_over_many_blocks() {
        // Enough 32-centre blocks for the AVX2 pass to spill its `i32` lanes more
        // than once with every term at its bound, with and without a last partial
        // block, and a width of exactly one block.
        let patterns: [fn(usize, usize) -> bool; 4] = [
            |x, y| (x + y) % 2 == 0,
            |x, _| (x / 2) % 2 == 0,
            |x, _| x % 2 == 0 || x % 5 == 0,
            |x, y| (x / 3 + y) % 2 == 0,
        ];
        for (w, h) in [(34, 600), (35, 300), (66, 300), (1026, 20), (1000, 20)] {
            for p in patterns {
                let px: Vec<u8> = (0..w * h)
                    .map(|i| if p(i % w, i / w) { 255 } else { 0 })
                    .collect();
                let (fast, reference) = sums_u8(w, h, &px);
                assert_eq!(fast, reference, "{w}x{h}");
            }
        }
    }

    #[test]
    fn extreme_16_bit_images() {
        let (w, h) = (301, 4);
        for p in [
            |x: usize, y: usize| (x + y) % 2 == 0,
            |x, _| (x / 2) % 2 == 0,
        ] {
            let px: Vec<u16> = (0..w * h)
                .map(|i| if p(i % w, i / w) { u16::MAX } else { 0 })
                .collect();
            let (fast, reference) = sums_u16(w, h, &px);
            assert_eq!(fast, reference);
        }
        let px = random_u16(1030, 3, 8);
        let (fast, reference) = sums_u16(1030, 3, &px);
        assert_eq!(fast, reference);
    }

    #[test]
    fn a_histogram_alone_is_the_pass_s() {
        let px = random_u8(37, 11, 3);
        let img = GrayImage::new_u8(37, 11, &px).unwrap();
        let RowsView::U8(rows) = img.rows() else {
            unreachable!()
        };
        assert_eq!(histogram_u8(&rows), row_pass_u8(&rows).hist);
        let px = random_u16(37, 11, 3);
        let img = GrayImage::new_u16(37, 11, &px).unwrap();
        let RowsView::U16(rows) = img.rows() else {
            unreachable!()
        };
        assert_eq!(histogram_u16(&rows), row_pass_u16(&rows).hist);
    }

    proptest! {
        #[test]
        fn the_8_bit_pass_is_the_definition(
            (w, h, px) in (3usize..90, 3usize..9).prop_flat_map(|(w, h)| {
                (Just(w), Just(h), proptest::collection::vec(any::<u8>(), w * h))
            })
        ) {
            let (fast, reference) = sums_u8(w, h, &px);
            prop_assert_eq!(fast, reference);
        }

        #[test]
        fn the_8_bit_pass_is_the_definition_on_wide_rows(
            (w, h, px) in (30usize..300, 3usize..7).prop_flat_map(|(w, h)| {
                (Just(w), Just(h), proptest::collection::vec(any::<u8>(), w * h))
            })
        ) {
            let (fast, reference) = sums_u8(w, h, &px);
            prop_assert_eq!(fast, reference);
        }

        #[test]
        fn the_16_bit_pass_is_the_definition(
            (w, h, px) in (3usize..60, 3usize..9).prop_flat_map(|(w, h)| {
                (Just(w), Just(h), proptest::collection::vec(any::<u16>(), w * h))
            })
        ) {
            let (fast, reference) = sums_u16(w, h, &px);
            prop_assert_eq!(fast, reference);
        }
    }
}
