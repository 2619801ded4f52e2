//! SSIM (3DGS's and scikit-image's conventions): separable Gaussian window sums in f32
//! blocks, the uniform background's spans skipped, the map and its mean in f64.

use rhpipe_geometry::Vec3;

/// SSIM conventions (`evaluate.ssim_mode`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SsimMode {
    /// 3DGS / GaussianAvatars (the primary one).
    #[serde(rename = "3dgs")]
    Gs3d,
    Skimage,
}

const SSIM_RADIUS: usize = 5;

/// The normalised 11-tap Gaussian (sigma 1.5), computed in f64 and rounded once.
fn gaussian_taps() -> [f32; 2 * SSIM_RADIUS + 1] {
    let sigma = 1.5f64;
    let taps: [f64; 2 * SSIM_RADIUS + 1] = std::array::from_fn(|i| {
        let x = i as f64 - SSIM_RADIUS as f64;
        (-(x * x) / (2.0 * sigma * sigma)).exp()
    });
    let total: f64 = taps.iter().sum();
    taps.map(|t| (t / total) as f32)
}

/// One channel's SSIM map summed over the rows `rows` and the columns `cols` (f64).
///
/// The five window means (x, y, x², y², xy) come from separable Gaussian passes in f32 over
/// the image padded by the window radius. x and y are centred on 0.5 first (the padding,
/// "zero outside the image", is then -0.5). Why centred: the variances are differences of
/// window means (E[x²] - E[x]²), which lose digits to cancellation in f32 when the means are
/// large; about 0.5 they are small. Each pass is a loop of contiguous multiply-adds over a
/// row (vectorised: [`filter_rows`]); every value is the same sequence of operations
/// whatever the threads, the vector width and the blocks, and the row sums are added in
/// order.
///
/// Why in blocks of rows: an output row's vertical pass reads the horizontal pass of the
/// 2 · SSIM_RADIUS + 1 padded rows around it. A block computes those rows as it goes into a
/// ring of that many rows (~110 KB at 512 px, in cache) and reads them back at once; the
/// whole image's horizontal pass (5.3 MB a channel at 512 px, freshly allocated memory) was
/// written out and read back from memory. A block recomputes the 2 · SSIM_RADIUS rows it
/// shares with the one above it (+16% of the horizontal pass at 64 rows a block).
fn ssim_channel(
    a: &[Vec3],
    b: &[Vec3],
    channel: usize,
    width: usize,
    height: usize,
    rows: std::ops::Range<usize>,
    cols: std::ops::Range<usize>,
) -> f64 {
    use rayon::prelude::*;
    let blocks: Vec<std::ops::Range<usize>> =
        rows.clone().step_by(SSIM_BLOCK_ROWS).map(|start| start..(start + SSIM_BLOCK_ROWS).min(rows.end)).collect();
    let images = ChannelPair { a, b, channel, width, height };
    let row_sums: Vec<Vec<f64>> =
        blocks.into_par_iter().map(|block| images.block_row_sums(block, cols.clone())).collect();
    row_sums.iter().flatten().sum()
}

/// Columns per block of [`Spans::of_row`]'s test for content.
const SPAN_TEST_COLUMNS: usize = 16;

/// Output rows per block of [`ssim_channel`]'s passes.
const SSIM_BLOCK_ROWS: usize = 64;

/// One channel of the two images that SSIM compares.
struct ChannelPair<'a> {
    a: &'a [Vec3],
    b: &'a [Vec3],
    channel: usize,
    width: usize,
    height: usize,
}

impl ChannelPair<'_> {
    /// The SSIM map summed over `cols` for each output row of `block`, in order.
    fn block_row_sums(&self, block: std::ops::Range<usize>, cols: std::ops::Range<usize>) -> Vec<f64> {
        let (width, reach) = (self.width, 2 * SSIM_RADIUS + 1);
        let taps = gaussian_taps();
        // Where a window holds the background (white) alone in both images, its five means
        // are known: the same multiply-adds on constant inputs give the same constants. Only
        // the columns whose windows meet something else are filtered (`Spans`); the others
        // get the constants, the very values the passes would compute there.
        let [h_background, v_background] = background_moments(&taps);
        // The horizontal pass of padded row r (5 moments side by side) and its spans, in
        // slot r % reach.
        let mut ring = vec![0.0f32; reach * 5 * width];
        let mut ring_spans: Vec<Spans> = vec![Spans { width, content: None }; reach];
        let mut padded = vec![0.0f32; 5 * (width + 2 * SSIM_RADIUS)];
        let mut m = vec![0.0f32; 5 * width];
        let mut sums = Vec::with_capacity(block.len());
        for padded_row in block.start..block.end + reach - 1 {
            let slot = padded_row % reach;
            ring_spans[slot] = self.horizontal_row(
                padded_row,
                &taps,
                &h_background,
                &mut padded,
                &mut ring[slot * 5 * width..(slot + 1) * 5 * width],
            );
            let Some(row) = (padded_row + 1).checked_sub(reach) else { continue };
            if row < block.start {
                continue;
            }
            // The vertical pass and the SSIM map of output row `row` (padded rows
            // row..row + reach).
            let window = Spans::union(ring_spans.iter()).ranges();
            for (p, background) in v_background.iter().enumerate() {
                let moment = &mut m[p * width..(p + 1) * width];
                moment.fill(*background);
                for span in &window {
                    let at = |k: usize| ((row + k) % reach) * 5 * width + p * width;
                    filter_rows(&mut moment[span.clone()], &taps, |k| &ring[at(k) + span.start..at(k) + span.end]);
                }
            }
            sums.push(ssim_row_sum(&m, width, cols.clone()));
        }
        sums
    }

    /// Padded row `padded_row`'s horizontal pass into `out` (5 x width), with `buffers`
    /// (5 x padded width) for its centred values and products; returns the row's spans.
    fn horizontal_row(
        &self,
        padded_row: usize,
        taps: &[f32; 2 * SSIM_RADIUS + 1],
        background: &[f32; 5],
        buffers: &mut [f32],
        out: &mut [f32],
    ) -> Spans {
        let (width, pw) = (self.width, self.width + 2 * SSIM_RADIUS);
        let (xs, rest) = buffers.split_at_mut(pw);
        let (ys, rest) = rest.split_at_mut(pw);
        let (xx, rest) = rest.split_at_mut(pw);
        let (yy, xy) = rest.split_at_mut(pw);
        xs.fill(-0.5);
        ys.fill(-0.5);
        if let Some(row) = padded_row.checked_sub(SSIM_RADIUS).filter(|r| *r < self.height) {
            let pixels = row * width..(row + 1) * width;
            for ((x, y), (p, q)) in xs[SSIM_RADIUS..SSIM_RADIUS + width]
                .iter_mut()
                .zip(&mut ys[SSIM_RADIUS..SSIM_RADIUS + width])
                .zip(self.a[pixels.clone()].iter().zip(&self.b[pixels]))
            {
                (*x, *y) = (p[self.channel] - 0.5, q[self.channel] - 0.5);
            }
        }
        for i in 0..pw {
            (xx[i], yy[i], xy[i]) = (xs[i] * xs[i], ys[i] * ys[i], xs[i] * ys[i]);
        }
        let spans = Spans::of_row(xs, ys, width);
        let sources: [&[f32]; 5] = [xs, ys, xx, yy, xy];
        let ranges = spans.ranges();
        for ((moment, src), background) in out.chunks_mut(width).zip(sources).zip(background) {
            moment.fill(*background);
            for span in &ranges {
                filter_rows(&mut moment[span.clone()], taps, |k| &src[k + span.start..k + span.end]);
            }
        }
        spans
    }
}

/// The centred value of the white background.
const BACKGROUND: f32 = 0.5;

/// The five moments (x, y, x², y², xy) of an all-background window after the horizontal
/// pass, and after both passes, by the passes' own operations.
fn background_moments(taps: &[f32; 2 * SSIM_RADIUS + 1]) -> [[f32; 5]; 2] {
    let b = BACKGROUND;
    let filtered = |value: f32| {
        let mut out = [0.0f32];
        filter_rows(&mut out, taps, |_| std::slice::from_ref(&value));
        out[0]
    };
    let horizontal = [b, b, b * b, b * b, b * b].map(filtered);
    [horizontal, horizontal.map(filtered)]
}

/// The output columns of one row of a pass whose windows (2 · SSIM_RADIUS + 1 wide) may
/// meet a value other than the background: the border columns, whose windows reach the
/// padding (not background), and those around the row's other content (`None`: none).
#[derive(Clone)]
struct Spans {
    width: usize,
    content: Option<std::ops::Range<usize>>,
}

impl Spans {
    /// The spans of a padded row (`xs`, `ys`: the two centred images' rows, padding included).
    fn of_row(xs: &[f32], ys: &[f32], width: usize) -> Spans {
        let (r, reach) = (SSIM_RADIUS, 2 * SSIM_RADIUS);
        let differs = |p: &usize| xs[*p] != BACKGROUND || ys[*p] != BACKGROUND;
        // Blocks of columns are tested without a branch per column (vectorised), then the
        // first (last) block that differs column by column: the same columns as testing
        // each one, at a fraction of the time on the rows that are background alone.
        let block_differs = |b: &std::ops::Range<usize>| {
            xs[b.clone()]
                .iter()
                .zip(&ys[b.clone()])
                .fold(false, |any, (x, y)| any | (*x != BACKGROUND) | (*y != BACKGROUND))
        };
        let blocks =
            (r..r + width).step_by(SPAN_TEST_COLUMNS).map(|start| start..(start + SPAN_TEST_COLUMNS).min(r + width));
        let first = blocks.clone().find(block_differs).and_then(|b| b.into_iter().find(differs));
        let last = blocks.rev().find(block_differs).and_then(|b| b.into_iter().rev().find(differs));
        // A window starting at output column i covers padded columns i..=i + reach.
        let content = first.zip(last).map(|(first, last)| first.saturating_sub(reach)..(last + 1).min(width));
        Spans { width, content }
    }

    /// Spans covering those of every row in `rows` (the vertical pass's window).
    fn union<'s>(rows: impl Iterator<Item = &'s Spans> + Clone) -> Spans {
        let width = rows.clone().next().map_or(0, |s| s.width);
        let content = rows.filter_map(|s| s.content.clone()).reduce(|a, b| a.start.min(b.start)..a.end.max(b.end));
        Spans { width, content }
    }

    /// The ranges to filter, sorted and disjoint: both borders and the content.
    fn ranges(&self) -> Vec<std::ops::Range<usize>> {
        let border = SSIM_RADIUS.min(self.width);
        let mut ranges = [0..border, self.content.clone().unwrap_or(0..0), self.width - border..self.width];
        ranges.sort_by_key(|r| r.start);
        let mut merged: Vec<std::ops::Range<usize>> = Vec::with_capacity(ranges.len());
        for r in ranges.into_iter().filter(|r| !r.is_empty()) {
            match merged.last_mut() {
                Some(last) if r.start <= last.end => last.end = last.end.max(r.end),
                _ => merged.push(r),
            }
        }
        merged
    }
}

/// Outputs per block of [`filter_rows`] (four AVX2 registers of f32).
const FILTER_BLOCK: usize = 32;

/// `out[i] = Σ_k taps[k] · source(k)[i]`, added from 0 in tap order: a filter pass over one
/// row.
/// Compiled twice — for the baseline x86-64 target and with AVX2 (8 lanes), picked at run
/// time. Both do the same multiplications and additions per element in the same order (no
/// fused multiply-add), so the results are identical.
fn filter_rows<'a>(out: &mut [f32], taps: &[f32; 2 * SSIM_RADIUS + 1], source: impl Fn(usize) -> &'a [f32]) {
    #[inline(always)]
    fn pass<'a>(out: &mut [f32], taps: &[f32; 2 * SSIM_RADIUS + 1], source: impl Fn(usize) -> &'a [f32]) {
        let n = out.len();
        let sources: [&[f32]; 2 * SSIM_RADIUS + 1] = std::array::from_fn(|k| &source(k)[..n]);
        // A block of outputs takes every tap in registers before it is stored: one store per
        // output, not one per tap (the passes' time was their loads and stores).
        let mut blocks = out.chunks_exact_mut(FILTER_BLOCK);
        for (b, block) in (&mut blocks).enumerate() {
            let mut sums = [0.0f32; FILTER_BLOCK];
            for (t, src) in taps.iter().zip(&sources) {
                // (Indexed over the block's constant length: the sums stay in registers; the
                // iterator form of this loop ran ~30% slower.)
                let src = &src[b * FILTER_BLOCK..(b + 1) * FILTER_BLOCK];
                #[allow(clippy::needless_range_loop)]
                for i in 0..FILTER_BLOCK {
                    sums[i] += t * src[i];
                }
            }
            block.copy_from_slice(&sums);
        }
        let done = n - blocks.into_remainder().len();
        out[done..].fill(0.0);
        for (k, t) in taps.iter().enumerate() {
            for (o, v) in out[done..].iter_mut().zip(&sources[k][done..]) {
                *o += t * v;
            }
        }
    }
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx2")]
        unsafe fn pass_avx2<'a>(
            out: &mut [f32],
            taps: &[f32; 2 * SSIM_RADIUS + 1],
            source: impl Fn(usize) -> &'a [f32],
        ) {
            pass(out, taps, source)
        }
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2 (checked just above).
            return unsafe { pass_avx2(out, taps, source) };
        }
    }
    pass(out, taps, source)
}

/// The SSIM map summed over `cols` of one row, from its five window means (centred).
///
/// The map's values are computed first, side by side (independent f64 lanes: vectorised,
/// AVX2 where the CPU has it, the division included), then added in column order — the
/// same operations on each value and the same sum as one loop doing both.
fn ssim_row_sum(m: &[f32], width: usize, cols: std::ops::Range<usize>) -> f64 {
    #[inline(always)]
    fn map_values(m: &[f32], width: usize, cols: std::ops::Range<usize>, out: &mut [f64]) {
        let (c1, c2) = (0.01f64 * 0.01, 0.03f64 * 0.03);
        let [mx, my, mxx, myy, mxy]: [&[f32]; 5] =
            std::array::from_fn(|p| &m[p * width + cols.start..p * width + cols.end]);
        for i in 0..out.len() {
            let (dx, dy) = (f64::from(mx[i]), f64::from(my[i]));
            let (vx, vy, vxy) = (f64::from(mxx[i]) - dx * dx, f64::from(myy[i]) - dy * dy, f64::from(mxy[i]) - dx * dy);
            let (ux, uy) = (dx + 0.5, dy + 0.5);
            out[i] = ((2.0 * ux * uy + c1) * (2.0 * vxy + c2)) / ((ux * ux + uy * uy + c1) * (vx + vy + c2));
        }
    }
    let mut values = vec![0.0f64; cols.len()];
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx2")]
        unsafe fn map_values_avx2(m: &[f32], width: usize, cols: std::ops::Range<usize>, out: &mut [f64]) {
            map_values(m, width, cols, out)
        }
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2 (checked just above).
            unsafe { map_values_avx2(m, width, cols.clone(), &mut values) };
        } else {
            map_values(m, width, cols.clone(), &mut values);
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    map_values(m, width, cols.clone(), &mut values);
    let mut sum = 0.0f64;
    for v in values {
        sum += v;
    }
    sum
}

/// SSIM of two RGB images of `width x height` (values in [0, 1]). The window means are
/// f32 (within 1e-7 of the f64 references here: the golden tests); the SSIM map and its
/// mean are f64.
pub fn ssim(a: &[Vec3], b: &[Vec3], width: usize, height: usize, mode: SsimMode) -> f64 {
    let (rows, cols) = match mode {
        SsimMode::Gs3d => (0..height, 0..width),
        SsimMode::Skimage => {
            (SSIM_RADIUS..height.saturating_sub(SSIM_RADIUS), SSIM_RADIUS..width.saturating_sub(SSIM_RADIUS))
        }
    };
    let pixels = (rows.len() * cols.len()).max(1) as f64;
    (0..3).map(|c| ssim_channel(a, b, c, width, height, rows.clone(), cols.clone()) / pixels).sum::<f64>() / 3.0
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Both passes over every column, as before the background's columns were skipped.
    fn ssim_every_column(a: &[Vec3], b: &[Vec3], width: usize, height: usize) -> f64 {
        let taps = gaussian_taps();
        let (pw, ph) = (width + 2 * SSIM_RADIUS, height + 2 * SSIM_RADIUS);
        let mut channels = Vec::new();
        for channel in 0..3 {
            let centred = |image: &[Vec3]| -> Vec<f32> {
                let mut plane = vec![-0.5f32; pw * ph];
                for row in 0..height {
                    for col in 0..width {
                        plane[(row + SSIM_RADIUS) * pw + SSIM_RADIUS + col] = image[row * width + col][channel] - 0.5;
                    }
                }
                plane
            };
            let (x, y) = (centred(a), centred(b));
            let mut horizontal = vec![0.0f32; ph * 5 * width];
            for row in 0..ph {
                let (xs, ys) = (&x[row * pw..(row + 1) * pw], &y[row * pw..(row + 1) * pw]);
                let products: [Vec<f32>; 3] = [
                    xs.iter().map(|v| v * v).collect(),
                    ys.iter().map(|v| v * v).collect(),
                    xs.iter().zip(ys).map(|(u, v)| u * v).collect(),
                ];
                let sources: [&[f32]; 5] = [xs, ys, &products[0], &products[1], &products[2]];
                for (moment, src) in horizontal[row * 5 * width..(row + 1) * 5 * width].chunks_mut(width).zip(sources) {
                    filter_rows(moment, &taps, |k| &src[k..k + width]);
                }
            }
            let mut row_sums = Vec::new();
            for row in 0..height {
                let mut m = vec![0.0f32; 5 * width];
                filter_rows(&mut m, &taps, |k| &horizontal[(row + k) * 5 * width..(row + k + 1) * 5 * width]);
                row_sums.push(ssim_row_sum(&m, width, 0..width));
            }
            channels.push(row_sums.iter().sum::<f64>() / (width * height) as f64);
        }
        channels.iter().sum::<f64>() / 3.0
    }

    #[test]
    fn skipping_the_background_changes_no_bit() {
        // Two renders on white: blobs of different sizes, a white pixel inside one, content
        // touching the left border in one row, and an all-white image; tall enough for three
        // blocks of rows, the blobs across their boundaries.
        let (w, h) = (71usize, 2 * SSIM_BLOCK_ROWS + 25);
        let blob = |cx: f32, cy: f32, r: f32, shade: f32| -> Vec<Vec3> {
            (0..w * h)
                .map(|i| {
                    let (x, y) = ((i % w) as f32, (i / w) as f32);
                    let inside = (x - cx).powi(2) + (y - cy).powi(2) < r * r && i != 70 * w + 35;
                    let edge = i / w == 40 && i % w < 3;
                    if inside || edge {
                        [shade * (0.3 + 0.01 * x), 0.6 - 0.005 * y, shade]
                    } else {
                        [1.0; 3]
                    }
                })
                .collect()
        };
        let (a, b, white) = (blob(35.0, 76.0, 30.0, 0.8), blob(37.0, 74.0, 24.0, 0.7), vec![[1.0f32; 3]; w * h]);
        for (p, q) in [(&a, &b), (&b, &a), (&a, &white), (&white, &white)] {
            assert_eq!(ssim(p, q, w, h, SsimMode::Gs3d).to_bits(), ssim_every_column(p, q, w, h).to_bits());
        }
    }
}
