//! Direct convolution over tap lists: the engine behind the convolutions, transposed
//! convolutions and their gradients at stride 1 and, through phase planes, at larger strides.
//!
//! # The two operations
//!
//! Input is a stack of planes (`n` planes of `h x w`, row-major). A *tap* names one plane and
//! an offset `(dy, dx)`; it reads `in_t[y, x] = plane[y + dy, x + dx]` (0 outside the plane).
//! For an output of `n_out` planes of `oh x ow`:
//!
//! ```text
//! tap_conv:  out[o, y, x] = bias[o] + Σ_t w[o, t] · in_t[y, x]        (then LeakyReLU, optional)
//! tap_corr:  dw[o, t]    += Σ_{y,x} g[o, y, x] · in_t[y, x]
//! ```
//!
//! # Convolutions as taps ([`ConvPlan`])
//!
//! A convolution `y[o, h, w] = Σ_{c,i,j} k[o,c,i,j] · z[c, s·h + i - p, s·w + j - p]` is a
//! `tap_conv` over the *phase planes* of `z` (for stride `s`, `z_{a,b}[c, u, v] = z[c, s·u + a,
//! s·v + b]`; at stride 1 the planes are `z` itself): writing `i - p = s·q + r` with
//! `0 <= r < s`, tap `(c, i, j)` reads phase `(r_i, r_j)` of channel `c` at offset
//! `(q_i, q_j)`, weighted by `k[o, c, i, j]` in its natural order. Its weight gradient is the
//! `tap_corr` of the same taps with `g = dy`. Its input gradient (the transposed convolution)
//! splits the *output* into phases instead: phase `(a, b)` of `dz` is a `tap_conv` over the
//! planes of `dy` with the taps `(o, i, j)` for which `i - p - a` and `j - p - b` are multiples
//! of `s`, at offset `-(i - p - a) / s`, weighted by `k[o, c, i, j]`.
//!
//! # Kernels
//!
//! The input is first copied into zero-padded planes, wide enough that every tap of every
//! output chunk reads inside the buffer: a tap is then one fixed offset and every load is a
//! plain unaligned load (no bounds checks or masks in the inner loops). The output is cut into
//! *chunks* of one SIMD vector of consecutive pixels inside one row; a microkernel holds `MR`
//! output channels by `V` chunks of accumulators in registers and streams over the taps: per
//! tap, `V` loads, `MR` broadcasts of the weights and `MR·V` fused multiply-adds. AVX-512: 16
//! lanes, `MR = 8`, `V = 3` (24 of the 32 registers; the weights are broadcast from memory
//! inside the FMAs); AVX2: 8 lanes, `MR = 4`, `V = 3` (all 16 registers: 12 accumulators,
//! 3 loaded vectors and one broadcast weight, since AVX2 has no broadcast operand; the tap
//! loop is written in assembly, as LLVM spilled an accumulator every tap from the same loop
//! in intrinsics); layers with fewer outputs trade rows for chunks (`conv_blocking`). Only
//! the last chunk of a row is stored under a mask. `CorrAcc` holds `MR` outputs by `NT` taps of
//! vector accumulators and streams over the chunks of a band of rows (AVX-512 4 x 6, AVX2
//! 2 x 6), keeping the band's gradient rows in L1 while it walks the taps. A scalar path
//! computes the same sums for other CPUs and for comparison. Outputs are written without a
//! zero fill first (`filled`).

// The microkernels index several register arrays (accumulators, loaded vectors, weights) by
// the same block indices, so their loops are written over the indices, as in the math.
#![allow(clippy::needless_range_loop)]

use std::mem::MaybeUninit;

use rayon::prelude::*;

use crate::simd::Isa;

/// A vector of `n` floats written by `fill` without a zero fill first (at these sizes the
/// allocator serves memory that would otherwise be zeroed by `memset`, a measurable share of
/// a training step). `fill` must write every one of the `n` elements.
pub(crate) fn filled(n: usize, fill: impl FnOnce(&mut [MaybeUninit<f32>])) -> Vec<f32> {
    let mut v = Vec::with_capacity(n);
    fill(&mut v.spare_capacity_mut()[..n]);
    // SAFETY: `fill` initialised all `n` elements (the callers' contract; each is a kernel
    // whose blocks and chunks cover its whole output, see `tap_conv`).
    unsafe { v.set_len(n) };
    v
}

/// One tap: a plane of the input and the offset it is read at.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct Tap {
    pub plane: usize,
    pub dy: isize,
    pub dx: isize,
}

/// `n` input planes of `h x w`. With `phases == 1` they are `data` itself (contiguous);
/// with `phases == s > 1` they are the `s x s` phase planes of `data`'s channels of
/// `s·h x s·w` (module doc: plane `(c·s + a)·s + b` holds `data[c, s·u + a, s·v + b]`), read
/// in place, so a strided layer copies its input once (into [`Padded`]), not twice.
#[derive(Clone, Copy)]
pub(crate) struct Planes<'a> {
    pub data: &'a [f32],
    pub h: usize,
    pub w: usize,
    pub phases: usize,
}

/// Vector width of an instruction set and the register blocking of `tap_corr` (`MR` outputs
/// x `NT` taps: AVX-512 4 x 6 = 24 accumulators, 4 gradient vectors and one input vector in
/// 32 registers, AVX2 2 x 6 = 12 + 2 + 1 in 16, without spills).
fn shape(isa: Isa) -> (usize, usize, usize) {
    match isa {
        Isa::Avx512 => (16, 4, 6),
        Isa::Avx2 | Isa::Scalar => (8, 2, 6),
    }
}

/// The register blocking of `tap_conv`, `MR` outputs x `V` chunks: as many outputs per block
/// as the layer has (up to 8 with AVX-512, 4 with AVX2), the chunks filling the remaining
/// accumulator registers, so that a 3-channel output layer does not waste 5 of 8 rows.
fn conv_blocking(isa: Isa, n_out: usize) -> (usize, usize) {
    match (isa, n_out) {
        (Isa::Avx512, 1..=2) => (2, 8),
        (Isa::Avx512, 3) => (3, 6),
        (Isa::Avx512, 4) => (4, 5),
        (Isa::Avx512, _) => (8, 3),
        (_, 1..=2) => (2, 4),
        (_, 3) => (3, 3),
        _ => (4, 3),
    }
}

/// The most chunks a `tap_conv` tile holds.
const VMAX: usize = 8;

/// The input copied into zero-padded planes so that tap `t` of the chunk starting at output
/// pixel `(y, x0)` reads the vector at `data[y * stride + x0 + offsets[t]..][..lanes]`.
struct Padded {
    data: Vec<f32>,
    stride: usize,
    offsets: Vec<usize>,
    /// Zero rows above and columns left of each plane, and a plane's length.
    top: usize,
    left: usize,
    plane: usize,
}

impl Padded {
    fn new(isa: Isa, input: Planes, taps: &[Tap], (oh, ow): (usize, usize)) -> Padded {
        let (lanes, _, _) = shape(isa);
        let n_planes = taps.iter().map(|t| t.plane + 1).max().unwrap_or(0);
        let dy_min = taps.iter().map(|t| t.dy).min().unwrap_or(0);
        let dy_max = taps.iter().map(|t| t.dy).max().unwrap_or(0);
        let dx_min = taps.iter().map(|t| t.dx).min().unwrap_or(0);
        let dx_max = taps.iter().map(|t| t.dx).max().unwrap_or(0);
        let (h, w) = (input.h as isize, input.w as isize);
        // Rows read: dy_min ..= oh - 1 + dy_max; columns: dx_min ..= chunks·lanes - 1 + dx_max.
        let span = (ow.div_ceil(lanes) * lanes) as isize;
        let top = (-dy_min).max(0);
        let bottom = (oh as isize - 1 + dy_max - (h - 1)).max(0);
        let left = (-dx_min).max(0);
        let right = (span - 1 + dx_max - (w - 1)).max(0);
        let stride = (left + w + right) as usize;
        let rows = (top + h + bottom) as usize;
        let plane = rows * stride;
        let (top, left) = (top as usize, left as usize);
        let margins = Margins {
            top,
            left,
            stride,
            plane,
        };
        // fill_padded writes every element (see `filled`).
        let data = filled(n_planes * plane, |buf| {
            fill_padded(isa, buf, input, n_planes, margins)
        });
        let mut padded = Padded {
            data,
            stride,
            offsets: Vec::new(),
            top,
            left,
            plane,
        };
        padded.retarget(taps);
        padded
    }

    /// Points the offsets at other taps over the same planes, which must lie inside the
    /// margins this buffer was padded for.
    fn retarget(&mut self, taps: &[Tap]) {
        let (top, left, stride) = (self.top as isize, self.left as isize, self.stride as isize);
        self.offsets = taps
            .iter()
            .map(|t| {
                debug_assert!(
                    top + t.dy >= 0 && left + t.dx >= 0,
                    "tap outside the margins"
                );
                (t.plane * self.plane) as isize + (top + t.dy) * stride + left + t.dx
            })
            .map(|o| o as usize)
            .collect();
    }
}

/// Where [`Padded`] puts an input plane's values: `top` zero rows above, `left` zero columns
/// before each row of `stride` floats, planes of `plane` floats.
#[derive(Clone, Copy)]
struct Margins {
    top: usize,
    left: usize,
    stride: usize,
    plane: usize,
}

crate::simd::multiversion! {
    /// The `n_planes` planes of `input` into `buf` with zero margins (`m`), each element written
    /// once: per plane its zero rows and each row's zero margins, then the values. At stride 2
    /// the two column phases (`b` = 0, 1) of a row are planes `p` and `p + 1` and are taken
    /// apart in one pass over the row (pairs of floats into two rows, which the compiler
    /// vectorises as interleaved loads and shuffles at each level's width).
    fn fill_padded(buf: &mut [MaybeUninit<f32>], input: Planes, n_planes: usize, m: Margins) {
        let zero = MaybeUninit::new(0.0f32);
        let (h, w, s) = (input.h, input.w, input.phases);
        let (sh, sw) = (h * s, w * s);
        let values_end = m.left + w;
        for q in 0..n_planes {
            let plane = &mut buf[q * m.plane..][..m.plane];
            plane[..m.top * m.stride].fill(zero);
            plane[(m.top + h) * m.stride..].fill(zero);
            for row in plane[m.top * m.stride..][..h * m.stride].chunks_exact_mut(m.stride) {
                row[..m.left].fill(zero);
                row[values_end..].fill(zero);
            }
        }
        let mut p = 0;
        while p < n_planes {
            let (c, a, b) = (p / (s * s), (p / s) % s, p % s);
            let pair = s == 2 && b == 0 && p + 1 < n_planes;
            for y in 0..h {
                let src = &input.data[(c * sh + y * s + a) * sw..][..sw];
                let at = (m.top + y) * m.stride + m.left;
                if pair {
                    let (this, next) = buf.split_at_mut((p + 1) * m.plane);
                    let even = &mut this[p * m.plane + at..][..w];
                    let odd = &mut next[at..][..w];
                    for ((e, o), px) in even.iter_mut().zip(odd).zip(src.chunks_exact(2)) {
                        e.write(px[0]);
                        o.write(px[1]);
                    }
                } else if s == 1 {
                    // A plain copy (the strided loop below would stay scalar).
                    for (d, &v) in buf[p * m.plane + at..][..w].iter_mut().zip(src) {
                        d.write(v);
                    }
                } else {
                    let dst = &mut buf[p * m.plane + at..][..w];
                    for (d, &v) in dst.iter_mut().zip(src[b..].iter().step_by(s)) {
                        d.write(v);
                    }
                }
            }
            p += if pair { 2 } else { 1 };
        }
    }
}

/// One chunk of an output plane: row `y`, columns `x0..x0 + len`.
#[derive(Clone, Copy, Debug)]
struct Chunk {
    y: usize,
    x0: usize,
    len: usize,
}

/// The chunks of an `oh x ow` plane, `lanes` pixels each (shorter at row ends).
fn chunks(oh: usize, ow: usize, lanes: usize) -> Vec<Chunk> {
    let mut out = Vec::with_capacity(oh * ow.div_ceil(lanes));
    for y in 0..oh {
        for x0 in (0..ow).step_by(lanes) {
            out.push(Chunk {
                y,
                x0,
                len: lanes.min(ow - x0),
            });
        }
    }
    out
}

/// The weights `[n_out][n_taps]` of a [`tap_conv`], regrouped for the microkernels: per block
/// of `mr` outputs as `[tap][mr]` (zero rows past `n_out`), so that a microkernel reads one
/// tap's `mr` weights from consecutive floats. Packed once per layer call and shared by all
/// its items (repacking them for every item took 3% of a detection batch).
pub(crate) struct ConvWeights {
    packed: Vec<f32>,
    n_out: usize,
    n_taps: usize,
    /// `conv_blocking` of the path and `n_out`.
    mr: usize,
    v: usize,
}

impl ConvWeights {
    pub(crate) fn new(isa: Isa, w: &[f32], n_out: usize, n_taps: usize) -> Self {
        debug_assert_eq!(w.len(), n_out * n_taps);
        let (mr, v) = conv_blocking(isa, n_out);
        let blocks = n_out.div_ceil(mr);
        let mut packed = vec![0f32; blocks * n_taps * mr];
        for (o, row) in w.chunks_exact(n_taps.max(1)).enumerate().take(n_out) {
            let (b, m) = (o / mr, o % mr);
            let block = &mut packed[b * n_taps * mr..][..n_taps * mr];
            for (dst, &x) in block.iter_mut().skip(m).step_by(mr).zip(row) {
                *dst = x;
            }
        }
        ConvWeights {
            packed,
            n_out,
            n_taps,
            mr,
            v,
        }
    }
}

/// What a `tap_conv` does to each output after the sums.
#[derive(Clone, Copy)]
pub(crate) struct Epilogue<'a> {
    pub bias: Option<&'a [f32]>,
    /// LeakyReLU with this negative slope.
    pub leaky: Option<f32>,
}

/// A tile of up to `VMAX` chunks as the microkernels take it: each chunk's base in the padded
/// input and in an output plane, and its length (a short tile repeats its first chunk with
/// length 0, so the kernels need no special case).
#[derive(Clone, Copy)]
struct Tile {
    src: [usize; VMAX],
    dst: [usize; VMAX],
    len: [usize; VMAX],
}

/// `out[o, y, x] = bias[o] + Σ_t w[o, t] · in_t[y, x]` (module doc) for `w.n_out` planes of
/// `oh x ow` into `out`, with `w` packed from `[n_out][taps.len()]` on the same path. Runs in
/// parallel over blocks of outputs and tiles of chunks when `parallel`.
#[allow(clippy::too_many_arguments)]
pub(crate) fn tap_conv(
    isa: Isa,
    input: Planes,
    taps: &[Tap],
    w: &ConvWeights,
    (oh, ow): (usize, usize),
    epilogue: Epilogue,
    out: &mut [MaybeUninit<f32>],
    parallel: bool,
) {
    let padded = Padded::new(isa, input, taps, (oh, ow));
    tap_conv_padded(isa, &padded, w, (oh, ow), epilogue, out, parallel);
}

/// One input under several tap lists (the output phases of a strided layer's input
/// gradient, or of a transposed convolution): padded once, for all the lists, instead of
/// once per list.
pub(crate) struct SharedInput {
    isa: Isa,
    padded: Padded,
}

impl SharedInput {
    /// `input` padded for every tap of `lists`, whose outputs are `oh x ow` planes.
    pub(crate) fn new(isa: Isa, input: Planes, lists: &[&[Tap]], (oh, ow): (usize, usize)) -> Self {
        let all: Vec<Tap> = lists.iter().flat_map(|l| l.iter().copied()).collect();
        SharedInput {
            isa,
            padded: Padded::new(isa, input, &all, (oh, ow)),
        }
    }

    /// [`tap_conv`] of the shared input with `taps` (one of the lists it was made for).
    pub(crate) fn tap_conv(
        &mut self,
        taps: &[Tap],
        w: &ConvWeights,
        (oh, ow): (usize, usize),
        epilogue: Epilogue,
        out: &mut [MaybeUninit<f32>],
        parallel: bool,
    ) {
        self.padded.retarget(taps);
        tap_conv_padded(self.isa, &self.padded, w, (oh, ow), epilogue, out, parallel);
    }
}

/// [`tap_conv`] over an input already padded for its taps (`padded.offsets`).
fn tap_conv_padded(
    isa: Isa,
    padded: &Padded,
    w: &ConvWeights,
    (oh, ow): (usize, usize),
    epilogue: Epilogue,
    out: &mut [MaybeUninit<f32>],
    parallel: bool,
) {
    let (n_out, n_taps, mr, v) = (w.n_out, w.n_taps, w.mr, w.v);
    assert_eq!(padded.offsets.len(), n_taps, "weights for other taps");
    debug_assert_eq!(out.len(), n_out * oh * ow);
    debug_assert_eq!(
        (mr, v),
        conv_blocking(isa, n_out),
        "weights packed for another path"
    );
    let (lanes, _, _) = shape(isa);
    let packed = &w.packed;
    let tiles: Vec<Tile> = chunks(oh, ow, lanes)
        .chunks(v)
        .map(|cs| Tile {
            src: std::array::from_fn(|v| {
                let c = cs.get(v).unwrap_or(&cs[0]);
                c.y * padded.stride + c.x0
            }),
            dst: std::array::from_fn(|v| {
                let c = cs.get(v).unwrap_or(&cs[0]);
                c.y * ow + c.x0
            }),
            len: std::array::from_fn(|v| cs.get(v).map_or(0, |c| c.len)),
        })
        .collect();
    let blocks = n_out.div_ceil(mr);
    let plane = oh * ow;
    // Each block's biases, gathered once per call rather than once per tile (building the
    // array was most of the per-tile call overhead).
    let biases: Vec<[f32; 8]> = (0..blocks)
        .map(|b| {
            let o0 = b * mr;
            std::array::from_fn(|m| match epilogue.bias {
                Some(bs) if o0 + m < n_out && m < mr => bs[o0 + m],
                _ => 0.0,
            })
        })
        .collect();
    let run = |b: usize, tile: &Tile, out: OutPtr| {
        let wb = &packed[b * n_taps * mr..][..n_taps * mr];
        let o0 = b * mr;
        let valid = mr.min(n_out - o0);
        let bias = &biases[b];
        // SAFETY: each (block, tile) pair writes only its own outputs `o0..o0 + valid` at its
        // own chunks, so concurrent pairs write disjoint elements of `out`, which outlives
        // the calls; every read `src + offset + lane` lies inside the padded input (Padded).
        unsafe {
            let dst = out.0.add(o0 * plane);
            let leaky = epilogue.leaky;
            match (isa, mr) {
                #[cfg(target_arch = "x86_64")]
                (Isa::Avx512, 8) => {
                    x86::conv_avx512::<8, 3>(padded, wb, tile, valid, bias, leaky, dst, plane)
                }
                #[cfg(target_arch = "x86_64")]
                (Isa::Avx512, 4) => {
                    x86::conv_avx512::<4, 5>(padded, wb, tile, valid, bias, leaky, dst, plane)
                }
                #[cfg(target_arch = "x86_64")]
                (Isa::Avx512, 3) => {
                    x86::conv_avx512::<3, 6>(padded, wb, tile, valid, bias, leaky, dst, plane)
                }
                #[cfg(target_arch = "x86_64")]
                (Isa::Avx512, _) => {
                    x86::conv_avx512::<2, 8>(padded, wb, tile, valid, bias, leaky, dst, plane)
                }
                #[cfg(target_arch = "x86_64")]
                (Isa::Avx2, 4) => {
                    x86::conv_avx2::<4, 3>(padded, wb, tile, valid, bias, leaky, dst, plane)
                }
                #[cfg(target_arch = "x86_64")]
                (Isa::Avx2, 3) => {
                    x86::conv_avx2::<3, 3>(padded, wb, tile, valid, bias, leaky, dst, plane)
                }
                #[cfg(target_arch = "x86_64")]
                (Isa::Avx2, _) => {
                    x86::conv_avx2::<2, 4>(padded, wb, tile, valid, bias, leaky, dst, plane)
                }
                _ => conv_scalar(padded, wb, mr, tile, valid, bias, leaky, dst, plane),
            }
        }
    };
    let ptr = OutPtr(out.as_mut_ptr().cast::<f32>());
    if parallel {
        (0..blocks * tiles.len())
            .into_par_iter()
            .with_min_len(4)
            .for_each(|k| run(k / tiles.len(), &tiles[k % tiles.len()], ptr));
    } else {
        for b in 0..blocks {
            for tile in &tiles {
                run(b, tile, ptr);
            }
        }
    }
}

/// Pixels per band of [`CorrAcc::add`]: the band's gradient rows of `MR` outputs (16 KiB with
/// AVX-512) stay in L1 while the kernel walks all taps over them. A band is whole rows, so a
/// 64-wide plane takes 16 rows and a 16x16 plane is one band: each kernel call then streams
/// as many chunks as it can between loading and storing its accumulators.
const BAND_PIXELS: usize = 1024;

/// The sums `dw[o, t] = Σ g[o, y, x] · in_t[y, x]` (module doc) over any number of items
/// ([`CorrAcc::add`] adds one, [`CorrAcc::merge`] joins two). Inside an item the kernels
/// accumulate vectors of lanes for one block of `MR` outputs at a time (`[tap block][mr][nt]
/// [lanes]`, a few hundred KiB at most, so it stays in L2); each block's lanes are then summed
/// by halving trees (independent vector adds, not one long chain of scalar adds per weight).
pub(crate) struct CorrAcc {
    isa: Isa,
    n_out: usize,
    n_taps: usize,
    /// `[n_out][n_taps]`.
    dw: Vec<f32>,
    /// One block of outputs' vector accumulators.
    lanes: Vec<f32>,
}

impl CorrAcc {
    /// Zero sums of `n_out x n_taps` weights on the path `isa`.
    pub(crate) fn new(isa: Isa, n_out: usize, n_taps: usize) -> Self {
        let (lanes, mr, nt) = shape(isa);
        CorrAcc {
            isa,
            n_out,
            n_taps,
            dw: vec![0f32; n_out * n_taps],
            lanes: vec![0f32; n_taps.div_ceil(nt) * mr * nt * lanes],
        }
    }

    /// Adds items: `dw[o, t] += Σ_{y,x} g[o, y, x] · in_t[y, x]` for each `(input, g)`, `g`:
    /// `n_out` planes of `oh x ow`, over the `n_taps` taps of `input`. A block of outputs
    /// takes all the items before its lanes are summed, so that small planes (16x16: one
    /// vector of FMAs per weight and item) do not pay a reduction per item.
    pub(crate) fn add(
        &mut self,
        items: &[(Planes, &[f32])],
        taps: &[Tap],
        (oh, ow): (usize, usize),
    ) {
        let (isa, n_out, n_taps) = (self.isa, self.n_out, self.n_taps);
        debug_assert_eq!(taps.len(), n_taps);
        let (lanes, mr, nt) = shape(isa);
        let padded: Vec<Padded> = items
            .iter()
            .map(|(input, g)| {
                debug_assert_eq!(g.len(), n_out * oh * ow);
                Padded::new(isa, *input, taps, (oh, ow))
            })
            .collect();
        let Some(first) = padded.first() else { return };
        let all = chunks(oh, ow, lanes);
        let per_row = ow.div_ceil(lanes);
        let band_rows = (BAND_PIXELS / ow).max(1);
        let plane = oh * ow;
        let tap_blocks = n_taps.div_ceil(nt);
        // Whole blocks of taps: the missing ones read offset 0 (inside the buffer); their sums
        // are never read. Every item's padded planes have the same layout, so the same offsets.
        let mut offsets = first.offsets.clone();
        offsets.resize(tap_blocks * nt, 0);
        // Rows of a missing output (past `n_out` in the last block) read zeros.
        let zeros = vec![0f32; plane];
        for o0 in (0..n_out).step_by(mr) {
            let mo = mr.min(n_out - o0);
            self.lanes.iter_mut().for_each(|a| *a = 0.0);
            for ((_, g), padded) in items.iter().zip(&padded) {
                let rows: [*const f32; 4] = std::array::from_fn(|m| {
                    if m < mo {
                        g[(o0 + m) * plane..].as_ptr()
                    } else {
                        zeros.as_ptr()
                    }
                });
                for y0 in (0..oh).step_by(band_rows) {
                    let y1 = (y0 + band_rows).min(oh);
                    let band = &all[y0 * per_row..y1 * per_row];
                    for tb in 0..tap_blocks {
                        let offs = &offsets[tb * nt..][..nt];
                        let a = &mut self.lanes[tb * mr * nt * lanes..][..mr * nt * lanes];
                        // SAFETY: `rows` point at `plane` floats each, which the chunks index;
                        // every read of the padded input lies inside it (Padded), the padding
                        // taps' too.
                        unsafe {
                            match isa {
                                #[cfg(target_arch = "x86_64")]
                                Isa::Avx512 => x86::corr_avx512(
                                    padded,
                                    offs.try_into().expect("6 taps"),
                                    &rows,
                                    (y0, y1),
                                    ow,
                                    a,
                                ),
                                #[cfg(target_arch = "x86_64")]
                                Isa::Avx2 => x86::corr_avx2(
                                    padded,
                                    offs.try_into().expect("6 taps"),
                                    &rows,
                                    (y0, y1),
                                    ow,
                                    a,
                                ),
                                _ => corr_scalar(padded, offs, &rows[..mr], band, ow, a, lanes),
                            }
                        }
                    }
                }
            }
            for m in 0..mo {
                let dw = &mut self.dw[(o0 + m) * n_taps..][..n_taps];
                for (t, d) in dw.iter_mut().enumerate() {
                    let (tb, k) = (t / nt, t % nt);
                    let v = &self.lanes[((tb * mr + m) * nt + k) * lanes..][..lanes];
                    *d += match lanes {
                        16 => lane_sum::<16>(v),
                        _ => lane_sum::<8>(v),
                    };
                }
            }
        }
    }

    /// Adds another accumulator's sums (of other items) to these.
    pub(crate) fn merge(mut self, other: &CorrAcc) -> Self {
        debug_assert_eq!(self.dw.len(), other.dw.len());
        self.dw.iter_mut().zip(&other.dw).for_each(|(a, b)| *a += b);
        self
    }

    /// `dw: [n_out][n_taps]`.
    pub(crate) fn finish(self) -> Vec<f32> {
        self.dw
    }
}

/// The sum of `N` lanes by a halving tree: `log2 N` steps of independent adds, which the
/// compiler turns into a few vector adds and shuffles.
#[inline(always)]
pub(crate) fn lane_sum<const N: usize>(v: &[f32]) -> f32 {
    let mut a: [f32; N] = v[..N].try_into().expect("N lanes");
    let mut n = N;
    while n > 1 {
        n /= 2;
        for i in 0..n {
            a[i] += a[i + n];
        }
    }
    a[0]
}

/// A raw output pointer that may cross threads: the callers guarantee disjoint writes.
#[derive(Clone, Copy)]
struct OutPtr(*mut f32);
// SAFETY: see `tap_conv`: every task writes a disjoint set of elements.
unsafe impl Send for OutPtr {}
unsafe impl Sync for OutPtr {}

#[inline(always)]
fn leaky(v: f32, slope: Option<f32>) -> f32 {
    match slope {
        Some(s) if v < 0.0 => v * s,
        _ => v,
    }
}

/// The scalar microkernel: the same sums in plain Rust.
///
/// # Safety
/// `dst` must point at `valid` output planes of `plane` floats.
#[allow(clippy::too_many_arguments)]
unsafe fn conv_scalar(
    input: &Padded,
    wb: &[f32],
    mr: usize,
    tile: &Tile,
    valid: usize,
    bias: &[f32; 8],
    slope: Option<f32>,
    dst: *mut f32,
    plane: usize,
) {
    for v in 0..VMAX {
        let len = tile.len[v];
        let mut acc = vec![0f32; mr * len];
        for (t, &off) in input.offsets.iter().enumerate() {
            let x = &input.data[tile.src[v] + off..][..len];
            for m in 0..valid {
                let wv = wb[t * mr + m];
                for (a, xv) in acc[m * len..][..len].iter_mut().zip(x) {
                    *a += wv * xv;
                }
            }
        }
        for m in 0..valid {
            let row = dst.add(m * plane + tile.dst[v]);
            for l in 0..len {
                *row.add(l) = leaky(acc[m * len + l] + bias[m], slope);
            }
        }
    }
}

/// The scalar correlation kernel, with the vector kernels' accumulator layout.
///
/// # Safety
/// `rows` point at output-gradient planes that the chunks index (rows of `ow`).
unsafe fn corr_scalar(
    input: &Padded,
    offs: &[usize],
    rows: &[*const f32],
    band: &[Chunk],
    ow: usize,
    acc: &mut [f32],
    lanes: usize,
) {
    for c in band {
        let src = c.y * input.stride + c.x0;
        for (m, row) in rows.iter().enumerate() {
            let gr = std::slice::from_raw_parts(row.add(c.y * ow + c.x0), c.len);
            for (t, &off) in offs.iter().enumerate() {
                let x = &input.data[src + off..][..c.len];
                let a = &mut acc[(m * offs.len() + t) * lanes..][..c.len];
                for l in 0..c.len {
                    a[l] += gr[l] * x[l];
                }
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    //! The AVX-512 and AVX2 microkernels (see the module doc for their shapes).

    use std::arch::x86_64::*;

    use super::{Padded, Tile};

    /// # Safety
    /// AVX-512F must be available; `dst` points at `valid <= 8` output planes of `plane`
    /// floats; `wb` holds `offsets.len() * 8` weights; the tile's reads lie inside `input`.
    #[target_feature(enable = "avx512f")]
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn conv_avx512<const MR: usize, const V: usize>(
        input: &Padded,
        wb: &[f32],
        tile: &Tile,
        valid: usize,
        bias: &[f32; 8],
        slope: Option<f32>,
        dst: *mut f32,
        plane: usize,
    ) {
        let mut acc = [[_mm512_setzero_ps(); V]; MR];
        let base = input.data.as_ptr();
        let src: [*const f32; V] = std::array::from_fn(|v| base.add(tile.src[v]));
        let mut w = wb.as_ptr();
        for &off in &input.offsets {
            let xv: [__m512; V] = std::array::from_fn(|v| _mm512_loadu_ps(src[v].add(off)));
            for (m, row) in acc.iter_mut().enumerate() {
                let wm = _mm512_set1_ps(*w.add(m));
                for v in 0..V {
                    row[v] = _mm512_fmadd_ps(wm, xv[v], row[v]);
                }
            }
            w = w.add(MR);
        }
        let zero = _mm512_setzero_ps();
        let s = _mm512_set1_ps(slope.unwrap_or(1.0));
        for (m, row) in acc.iter().enumerate().take(valid) {
            let b = _mm512_set1_ps(bias[m]);
            for v in 0..V {
                let mut y = _mm512_add_ps(row[v], b);
                if slope.is_some() {
                    let neg = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(y, zero);
                    y = _mm512_mask_mul_ps(y, neg, y, s);
                }
                let mask: __mmask16 = ((1u32 << tile.len[v]) - 1) as u16;
                if mask == 0 {
                    continue;
                }
                _mm512_mask_storeu_ps(dst.add(m * plane + tile.dst[v]), mask, y);
            }
        }
    }

    /// The tap loop of the AVX2 block of 4 outputs x 3 chunks: 12 accumulators, 3 input
    /// vectors and a broadcast weight, all 16 ymm registers. Written in assembly because LLVM,
    /// given the same loop in intrinsics, rotates the accumulators through spare registers
    /// and spills one to the stack every tap (a store and a reload on an accumulator's chain:
    /// twice the time of the 4 x 2 block). With 12 independent FMA chains instead of 8 the
    /// loop is no longer bound by the FMA latency (4 cycles, 2 per cycle: 8 chains leave no
    /// slack).
    ///
    /// # Safety
    /// AVX2 and FMA must be available; `wb` holds `4 * offsets.len()` weights (tap-major, 4
    /// outputs each) and every `src[v] + offsets[t] .. + 8` lies inside one allocation.
    #[target_feature(enable = "avx2,fma")]
    unsafe fn taps_4x3_avx2(
        src: [*const f32; 3],
        offsets: &[usize],
        wb: &[f32],
    ) -> [[__m256; 3]; 4] {
        debug_assert!(wb.len() >= 4 * offsets.len());
        let z = _mm256_setzero_ps();
        let (mut a00, mut a01, mut a02, mut a10, mut a11, mut a12) = (z, z, z, z, z, z);
        let (mut a20, mut a21, mut a22, mut a30, mut a31, mut a32) = (z, z, z, z, z, z);
        if !offsets.is_empty() {
            // SAFETY: reads `offsets.len()` offsets and `4 * offsets.len()` weights, and the
            // input vectors the caller guarantees; writes only the registers named.
            std::arch::asm!(
                "2:",
                "mov {o}, qword ptr [{offs}]",
                "vmovups ymm12, ymmword ptr [{s0} + 4*{o}]",
                "vmovups ymm13, ymmword ptr [{s1} + 4*{o}]",
                "vmovups ymm14, ymmword ptr [{s2} + 4*{o}]",
                "vbroadcastss ymm15, dword ptr [{w}]",
                "vfmadd231ps ymm0, ymm15, ymm12",
                "vfmadd231ps ymm1, ymm15, ymm13",
                "vfmadd231ps ymm2, ymm15, ymm14",
                "vbroadcastss ymm15, dword ptr [{w} + 4]",
                "vfmadd231ps ymm3, ymm15, ymm12",
                "vfmadd231ps ymm4, ymm15, ymm13",
                "vfmadd231ps ymm5, ymm15, ymm14",
                "vbroadcastss ymm15, dword ptr [{w} + 8]",
                "vfmadd231ps ymm6, ymm15, ymm12",
                "vfmadd231ps ymm7, ymm15, ymm13",
                "vfmadd231ps ymm8, ymm15, ymm14",
                "vbroadcastss ymm15, dword ptr [{w} + 12]",
                "vfmadd231ps ymm9, ymm15, ymm12",
                "vfmadd231ps ymm10, ymm15, ymm13",
                "vfmadd231ps ymm11, ymm15, ymm14",
                "add {w}, 16",
                "add {offs}, 8",
                "dec {n}",
                "jnz 2b",
                offs = inout(reg) offsets.as_ptr() => _,
                w = inout(reg) wb.as_ptr() => _,
                n = inout(reg) offsets.len() => _,
                o = out(reg) _,
                s0 = in(reg) src[0],
                s1 = in(reg) src[1],
                s2 = in(reg) src[2],
                inout("ymm0") a00,
                inout("ymm1") a01,
                inout("ymm2") a02,
                inout("ymm3") a10,
                inout("ymm4") a11,
                inout("ymm5") a12,
                inout("ymm6") a20,
                inout("ymm7") a21,
                inout("ymm8") a22,
                inout("ymm9") a30,
                inout("ymm10") a31,
                inout("ymm11") a32,
                out("ymm12") _,
                out("ymm13") _,
                out("ymm14") _,
                out("ymm15") _,
                options(nostack, readonly),
            );
        }
        [
            [a00, a01, a02],
            [a10, a11, a12],
            [a20, a21, a22],
            [a30, a31, a32],
        ]
    }

    /// The lanes `0..len` of an 8-lane AVX2 vector as a load/store mask.
    #[target_feature(enable = "avx2")]
    unsafe fn lanes256(len: usize) -> __m256i {
        let idx = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
        _mm256_cmpgt_epi32(_mm256_set1_epi32(len as i32), idx)
    }

    /// # Safety
    /// AVX2 and FMA must be available; as [`conv_avx512`] with `valid <= 4` and
    /// `offsets.len() * 4` weights.
    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn conv_avx2<const MR: usize, const V: usize>(
        input: &Padded,
        wb: &[f32],
        tile: &Tile,
        valid: usize,
        bias: &[f32; 8],
        slope: Option<f32>,
        dst: *mut f32,
        plane: usize,
    ) {
        let mut acc = [[_mm256_setzero_ps(); V]; MR];
        let base = input.data.as_ptr();
        let src: [*const f32; V] = std::array::from_fn(|v| base.add(tile.src[v]));
        if MR == 4 && V == 3 {
            let block = taps_4x3_avx2([src[0], src[1], src[2]], &input.offsets, wb);
            for (m, row) in block.iter().enumerate() {
                for (v, a) in row.iter().enumerate() {
                    acc[m][v] = *a;
                }
            }
        } else {
            let mut w = wb.as_ptr();
            for &off in &input.offsets {
                let xv: [__m256; V] = std::array::from_fn(|v| _mm256_loadu_ps(src[v].add(off)));
                for (m, row) in acc.iter_mut().enumerate() {
                    let wm = _mm256_broadcast_ss(&*w.add(m));
                    for v in 0..V {
                        row[v] = _mm256_fmadd_ps(wm, xv[v], row[v]);
                    }
                }
                w = w.add(MR);
            }
        }
        let zero = _mm256_setzero_ps();
        let s = _mm256_set1_ps(slope.unwrap_or(1.0));
        for (m, row) in acc.iter().enumerate().take(valid) {
            let b = _mm256_set1_ps(bias[m]);
            for v in 0..V {
                let mut y = _mm256_add_ps(row[v], b);
                if slope.is_some() {
                    let neg = _mm256_cmp_ps::<_CMP_LT_OQ>(y, zero);
                    y = _mm256_blendv_ps(y, _mm256_mul_ps(y, s), neg);
                }
                let p = dst.add(m * plane + tile.dst[v]);
                match tile.len[v] {
                    8 => _mm256_storeu_ps(p, y),
                    0 => {}
                    n => _mm256_maskstore_ps(p, lanes256(n), y),
                }
            }
        }
    }

    /// # Safety
    /// AVX-512F must be available; `rows` point at 4 output-gradient planes of rows of `ow`;
    /// `acc` holds `4 * 6 * 16` floats; the taps' reads over the rows `y0..y1` lie inside
    /// `input`.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn corr_avx512(
        input: &Padded,
        offs: &[usize; 6],
        rows: &[*const f32; 4],
        (y0, y1): (usize, usize),
        ow: usize,
        acc: &mut [f32],
    ) {
        const MR: usize = 4;
        const NT: usize = 6;
        const L: usize = 16;
        let ap = acc.as_mut_ptr();
        let mut a = [[_mm512_setzero_ps(); NT]; MR];
        for m in 0..MR {
            for t in 0..NT {
                a[m][t] = _mm512_loadu_ps(ap.add((m * NT + t) * L));
            }
        }
        let base = input.data.as_ptr();
        // One chunk's 24 FMAs: 4 gradient vectors and 6 input vectors, 2.4 FMAs per load (a
        // macro, not a closure, so that it is compiled with this function's target features).
        macro_rules! step {
            ($src:expr, $g:expr) => {{
                let (src, g): (*const f32, [__m512; MR]) = ($src, $g);
                for t in 0..NT {
                    let xv = _mm512_loadu_ps(src.add(offs[t]));
                    for m in 0..MR {
                        a[m][t] = _mm512_fmadd_ps(g[m], xv, a[m][t]);
                    }
                }
            }};
        }
        // Running pointers along each row, as in `corr_avx2` (no chunk list to read, no index
        // arithmetic per chunk); only a row's last, short chunk is loaded under a mask.
        let (full, tail) = (ow / L, ow % L);
        let tail_mask: __mmask16 = ((1u32 << tail) - 1) as u16;
        for y in y0..y1 {
            let mut gp: [*const f32; MR] = std::array::from_fn(|m| rows[m].add(y * ow));
            let mut src = base.add(y * input.stride);
            for _ in 0..full {
                step!(src, std::array::from_fn(|m| _mm512_loadu_ps(gp[m])));
                gp = gp.map(|p| p.add(L));
                src = src.add(L);
            }
            if tail > 0 {
                step!(
                    src,
                    std::array::from_fn(|m| _mm512_maskz_loadu_ps(tail_mask, gp[m]))
                );
            }
        }
        for m in 0..MR {
            for t in 0..NT {
                _mm512_storeu_ps(ap.add((m * NT + t) * L), a[m][t]);
            }
        }
    }

    /// # Safety
    /// AVX2 and FMA must be available; as [`corr_avx512`] over the rows `y0..y1` (a band's),
    /// with the first 2 of `rows`, 6 taps and `acc` of `2 * 6 * 8` floats.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn corr_avx2(
        input: &Padded,
        offs: &[usize; 6],
        rows: &[*const f32; 4],
        (y0, y1): (usize, usize),
        ow: usize,
        acc: &mut [f32],
    ) {
        const MR: usize = 2;
        const NT: usize = 6;
        const L: usize = 8;
        let ap = acc.as_mut_ptr();
        let mut a = [[_mm256_setzero_ps(); NT]; MR];
        for m in 0..MR {
            for t in 0..NT {
                a[m][t] = _mm256_loadu_ps(ap.add((m * NT + t) * L));
            }
        }
        let base = input.data.as_ptr();
        // One chunk's 12 FMAs (a macro, not a closure, so that it is compiled with this
        // function's target features).
        macro_rules! step {
            ($src:expr, $g0:expr, $g1:expr) => {{
                let (src, g0, g1) = ($src, $g0, $g1);
                for t in 0..NT {
                    let xv = _mm256_loadu_ps(src.add(offs[t]));
                    a[0][t] = _mm256_fmadd_ps(g0, xv, a[0][t]);
                    a[1][t] = _mm256_fmadd_ps(g1, xv, a[1][t]);
                }
            }};
        }
        // Running pointers along each row (no per-chunk index arithmetic, which took a tenth
        // of the loop); only a row's last, short chunk is loaded under a mask.
        let (full, tail) = (ow / L, ow % L);
        for y in y0..y1 {
            let (mut g0p, mut g1p) = (rows[0].add(y * ow), rows[1].add(y * ow));
            let mut src = base.add(y * input.stride);
            for _ in 0..full {
                step!(src, _mm256_loadu_ps(g0p), _mm256_loadu_ps(g1p));
                g0p = g0p.add(L);
                g1p = g1p.add(L);
                src = src.add(L);
            }
            if tail > 0 {
                let mask = lanes256(tail);
                let g0 = _mm256_maskload_ps(g0p, mask);
                let g1 = _mm256_maskload_ps(g1p, mask);
                step!(src, g0, g1);
            }
        }
        for m in 0..MR {
            for t in 0..NT {
                _mm256_storeu_ps(ap.add((m * NT + t) * L), a[m][t]);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The plain definition, for comparison.
    fn reference_conv(
        input: Planes,
        taps: &[Tap],
        w: &[f32],
        n_out: usize,
        oh: usize,
        ow: usize,
        bias: &[f32],
    ) -> Vec<f32> {
        let mut out = vec![0f32; n_out * oh * ow];
        for o in 0..n_out {
            for y in 0..oh {
                for x in 0..ow {
                    let mut s = bias[o];
                    for (t, tap) in taps.iter().enumerate() {
                        let (yy, xx) = (y as isize + tap.dy, x as isize + tap.dx);
                        if yy >= 0 && xx >= 0 && (yy as usize) < input.h && (xx as usize) < input.w
                        {
                            s += w[o * taps.len() + t]
                                * input.data[tap.plane * input.h * input.w
                                    + yy as usize * input.w
                                    + xx as usize];
                        }
                    }
                    out[(o * oh + y) * ow + x] = s;
                }
            }
        }
        out
    }

    /// Every element of the padded planes, on every path, for strides 1, 2 and 3 and a plane
    /// count that leaves a stride-2 column phase without its pair: the value the tap reads
    /// (the phase plane's element, 0 outside the plane) at every offset the margins hold.
    #[test]
    fn padded_planes_hold_the_phase_planes_and_zeros() {
        for (s, channels, n_planes) in [(1, 3, 3), (2, 2, 8), (2, 2, 7), (3, 1, 9)] {
            let (h, w) = (5, 7);
            let raw = data(channels * h * s * w * s, 3);
            let input = Planes {
                data: &raw,
                h,
                w,
                phases: s,
            };
            let taps: Vec<Tap> = (0..n_planes)
                .flat_map(|plane| [(-2, -1), (1, 3)].map(|(dy, dx)| Tap { plane, dy, dx }))
                .collect();
            let value = |p: usize, y: isize, x: isize| -> f32 {
                if y < 0 || x < 0 || y >= h as isize || x >= w as isize {
                    return 0.0;
                }
                let (c, a, b) = (p / (s * s), (p / s) % s, p % s);
                raw[(c * h * s + y as usize * s + a) * w * s + x as usize * s + b]
            };
            for isa in Isa::runnable() {
                let padded = Padded::new(isa, input, &taps, (h, w));
                assert_eq!(padded.data.len(), n_planes * padded.plane);
                let rows = padded.plane / padded.stride;
                for p in 0..n_planes {
                    for r in 0..rows {
                        for col in 0..padded.stride {
                            let (y, x) = (
                                r as isize - padded.top as isize,
                                col as isize - padded.left as isize,
                            );
                            assert_eq!(
                                padded.data[p * padded.plane + r * padded.stride + col],
                                value(p, y, x),
                                "{isa:?} stride {s}, plane {p}, row {r}, column {col}"
                            );
                        }
                    }
                }
            }
        }
    }

    fn as_uninit(v: &mut [f32]) -> &mut [MaybeUninit<f32>] {
        // SAFETY: same layout; the kernels only write initialised values.
        unsafe { &mut *(v as *mut [f32] as *mut [MaybeUninit<f32>]) }
    }

    fn data(n: usize, seed: u32) -> Vec<f32> {
        (0..n)
            .map(|i| (((i as u32).wrapping_mul(2654435761) ^ seed) % 1000) as f32 / 500.0 - 1.0)
            .collect()
    }

    /// Every available path computes the definition, on planes of odd sizes, offsets beyond the
    /// plane and output counts that leave partial blocks.
    #[test]
    fn every_path_computes_the_definition() {
        let (h, w, planes) = (7, 21, 3);
        let input_data = data(planes * h * w, 1);
        let input = Planes {
            data: &input_data,
            h,
            w,
            phases: 1,
        };
        let taps: Vec<Tap> = (0..planes)
            .flat_map(|p| {
                (-2..=2).flat_map(move |dy| (-3..=2).map(move |dx| Tap { plane: p, dy, dx }))
            })
            .collect();
        for n_out in [1usize, 2, 3, 4, 5, 9, 16] {
            let wts = data(n_out * taps.len(), 2);
            let bias = data(n_out, 3);
            let (oh, ow) = (h + 1, w - 2);
            let expect = reference_conv(input, &taps, &wts, n_out, oh, ow, &bias);
            for isa in Isa::runnable() {
                for parallel in [false, true] {
                    let mut out = vec![f32::NAN; n_out * oh * ow];
                    let ep = Epilogue {
                        bias: Some(&bias),
                        leaky: None,
                    };
                    tap_conv(
                        isa,
                        input,
                        &taps,
                        &ConvWeights::new(isa, &wts, n_out, taps.len()),
                        (oh, ow),
                        ep,
                        as_uninit(&mut out),
                        parallel,
                    );
                    let worst = out
                        .iter()
                        .zip(&expect)
                        .map(|(a, b)| (a - b).abs())
                        .fold(0f32, f32::max);
                    assert!(worst < 1e-4, "{isa:?} n_out {n_out}: {worst}");
                }
                // tap_corr against the same definition: dw[o,t] = Σ g[o] · in_t.
                let g = data(n_out * oh * ow, 4);
                let mut sums = CorrAcc::new(isa, n_out, taps.len());
                sums.add(&[(input, &g)], &taps, (oh, ow));
                let dw = sums.finish();
                for o in 0..n_out {
                    for (t, tap) in taps.iter().enumerate() {
                        let mut unit = vec![0f32; taps.len()];
                        unit[t] = 1.0;
                        let one = reference_conv(input, &[*tap], &[1.0], 1, oh, ow, &[0.0]);
                        let want: f32 = one
                            .iter()
                            .zip(&g[o * oh * ow..][..oh * ow])
                            .map(|(a, b)| a * b)
                            .sum();
                        let got = dw[o * taps.len() + t];
                        assert!(
                            (got - want).abs() < 1e-3 * (1.0 + want.abs()),
                            "{isa:?} dw[{o},{t}]: {got} vs {want}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn the_fused_leaky_relu_scales_negative_outputs() {
        let input_data = vec![1.0f32; 16];
        let input = Planes {
            data: &input_data,
            h: 4,
            w: 4,
            phases: 1,
        };
        let taps = [Tap {
            plane: 0,
            dy: 0,
            dx: 0,
        }];
        for isa in Isa::runnable() {
            let mut out = vec![0f32; 32];
            let ep = Epilogue {
                bias: None,
                leaky: Some(0.2),
            };
            tap_conv(
                isa,
                input,
                &taps,
                &ConvWeights::new(isa, &[2.0, -3.0], 2, 1),
                (4, 4),
                ep,
                as_uninit(&mut out),
                false,
            );
            assert!(out[..16].iter().all(|&v| v == 2.0), "{isa:?}");
            assert!(
                out[16..].iter().all(|&v| (v + 0.6).abs() < 1e-6),
                "{isa:?} {:?}",
                &out[16..]
            );
        }
    }
}
