//! A static 3-d tree for exact nearest-neighbour queries: registration's correspondence
//! search and skinning neighbourhoods, and the evaluation's visible Chamfer distance (which
//! must equal scipy's `cKDTree` answers, so the search is exact, not approximate).
//!
//! Built once over a point set: the points are permuted so that every subtree is a
//! contiguous range whose median element is the node (no pointers, no allocation per
//! node); small ranges are scanned linearly.

use crate::Vec3;

/// Ranges at most this long are leaves, scanned linearly.
const LEAF: usize = 12;

pub struct KdTree {
    /// Points in tree order.
    points: Vec<Vec3>,
    /// Original index of each point in tree order.
    index: Vec<u32>,
    /// Split axis of the node at each median position (unused inside leaves).
    axis: Vec<u8>,
}

fn dist2(a: Vec3, b: Vec3) -> f32 {
    let d = [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
}

impl KdTree {
    pub fn new(points: &[Vec3]) -> KdTree {
        let mut order: Vec<u32> = (0..points.len() as u32).collect();
        let mut axis = vec![0u8; points.len()];
        build(points, &mut order, &mut axis, 0);
        KdTree { points: order.iter().map(|&i| points[i as usize]).collect(), index: order, axis }
    }

    pub fn len(&self) -> usize {
        self.points.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// The nearest point: (original index, squared distance). `None` on an empty tree.
    pub fn nearest(&self, query: Vec3) -> Option<(u32, f32)> {
        let mut best = (u32::MAX, f32::INFINITY);
        self.visit_nearest(query, 0, self.points.len(), &mut best);
        (best.0 != u32::MAX).then_some(best)
    }

    fn visit_nearest(&self, q: Vec3, lo: usize, hi: usize, best: &mut (u32, f32)) {
        if hi - lo <= LEAF {
            for i in lo..hi {
                let d = dist2(q, self.points[i]);
                // Ties go to the lower original index, so answers do not depend on the build.
                if d < best.1 || (d == best.1 && self.index[i] < best.0) {
                    *best = (self.index[i], d);
                }
            }
            return;
        }
        let mid = (lo + hi) / 2;
        let axis = self.axis[mid] as usize;
        let p = self.points[mid];
        let diff = q[axis] - p[axis];
        let (near, far) = if diff < 0.0 { ((lo, mid), (mid + 1, hi)) } else { ((mid + 1, hi), (lo, mid)) };
        // The near side first: the candidates it leaves make the nodes above cheap to refuse.
        self.visit_nearest(q, near.0, near.1, best);
        let d = dist2(q, p);
        if d < best.1 || (d == best.1 && self.index[mid] < best.0) {
            *best = (self.index[mid], d);
        }
        if diff * diff <= best.1 {
            self.visit_nearest(q, far.0, far.1, best);
        }
    }

    /// The `k` nearest points, nearest first: (original index, squared distance), written
    /// into `out` (cleared first) so a caller can reuse one buffer.
    pub fn k_nearest(&self, query: Vec3, k: usize, out: &mut Vec<(u32, f32)>) {
        out.clear();
        if k == 0 {
            return;
        }
        self.visit_k(query, 0, self.points.len(), k, out);
    }

    fn offer(&self, i: usize, d: f32, k: usize, out: &mut Vec<(u32, f32)>) {
        let key = (d, self.index[i]);
        if out.len() == k {
            let last = out[k - 1];
            if (last.1, last.0) <= key {
                return;
            }
            out.pop();
        }
        let at = out.partition_point(|&(idx, dist)| (dist, idx) < key);
        out.insert(at, (self.index[i], d));
    }

    fn visit_k(&self, q: Vec3, lo: usize, hi: usize, k: usize, out: &mut Vec<(u32, f32)>) {
        if hi - lo <= LEAF {
            for i in lo..hi {
                self.offer(i, dist2(q, self.points[i]), k, out);
            }
            return;
        }
        let mid = (lo + hi) / 2;
        let axis = self.axis[mid] as usize;
        let p = self.points[mid];
        let diff = q[axis] - p[axis];
        let (near, far) = if diff < 0.0 { ((lo, mid), (mid + 1, hi)) } else { ((mid + 1, hi), (lo, mid)) };
        // The near side first: offered on the way down, the nodes above were mostly far
        // candidates inserted into `out` only to be pushed out again (the same answers: every
        // point not pruned is offered, in whatever order, and ties go by index).
        self.visit_k(q, near.0, near.1, k, out);
        self.offer(mid, dist2(q, p), k, out);
        let worst = if out.len() < k { f32::INFINITY } else { out[k - 1].1 };
        if diff * diff <= worst {
            self.visit_k(q, far.0, far.1, k, out);
        }
    }

    /// Every point within `radius` (original indices, in no particular order).
    pub fn within(&self, query: Vec3, radius: f32, out: &mut Vec<u32>) {
        out.clear();
        self.visit_within(query, radius * radius, 0, self.points.len(), out);
    }

    fn visit_within(&self, q: Vec3, r2: f32, lo: usize, hi: usize, out: &mut Vec<u32>) {
        if hi - lo <= LEAF {
            out.extend((lo..hi).filter(|&i| dist2(q, self.points[i]) <= r2).map(|i| self.index[i]));
            return;
        }
        let mid = (lo + hi) / 2;
        let axis = self.axis[mid] as usize;
        let p = self.points[mid];
        if dist2(q, p) <= r2 {
            out.push(self.index[mid]);
        }
        let diff = q[axis] - p[axis];
        if diff <= 0.0 || diff * diff <= r2 {
            self.visit_within(q, r2, lo, mid, out);
        }
        if diff >= 0.0 || diff * diff <= r2 {
            self.visit_within(q, r2, mid + 1, hi, out);
        }
    }
}

fn build(points: &[Vec3], order: &mut [u32], axis: &mut [u8], offset: usize) {
    if order.len() <= LEAF {
        return;
    }
    // Split the widest extent: balanced and robust for surface samples (thin in one axis).
    let mut lo = [f32::INFINITY; 3];
    let mut hi = [f32::NEG_INFINITY; 3];
    for &i in order.iter() {
        let p = points[i as usize];
        for k in 0..3 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    let a = (0..3).max_by(|&x, &y| (hi[x] - lo[x]).total_cmp(&(hi[y] - lo[y]))).unwrap_or(0);
    let mid = order.len() / 2;
    order.select_nth_unstable_by(mid, |&x, &y| points[x as usize][a].total_cmp(&points[y as usize][a]).then(x.cmp(&y)));
    axis[offset + mid] = a as u8;
    let (left, right) = order.split_at_mut(mid);
    build(points, left, axis, offset);
    build(points, &mut right[1..], axis, offset + mid + 1);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    fn cloud(n: usize, seed: u64) -> Vec<Vec3> {
        let mut rng = Rng::new(seed, 0);
        (0..n).map(|_| [rng.range(-1.0, 1.0), rng.range(-1.0, 1.0), rng.range(-0.1, 0.1)]).collect()
    }

    #[test]
    fn answers_equal_brute_force() {
        let points = cloud(5000, 1);
        let tree = KdTree::new(&points);
        let mut out = Vec::new();
        let mut within = Vec::new();
        for q in cloud(300, 2) {
            let mut brute: Vec<(u32, f32)> = points.iter().enumerate().map(|(i, p)| (i as u32, dist2(q, *p))).collect();
            brute.sort_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
            assert_eq!(tree.nearest(q), Some(brute[0]));
            tree.k_nearest(q, 10, &mut out);
            assert_eq!(out, brute[..10].to_vec());
            tree.within(q, 0.1, &mut within);
            within.sort_unstable();
            let mut expected: Vec<u32> = brute.iter().filter(|b| b.1 <= 0.1f32 * 0.1).map(|b| b.0).collect();
            expected.sort_unstable();
            assert_eq!(within, expected);
        }
    }

    #[test]
    fn ties_go_to_the_lower_index_whatever_the_tree() {
        // A grid with every point twice: each query has many equidistant neighbours.
        let grid: Vec<Vec3> =
            (0..2 * 343).map(|i| [(i % 7) as f32, ((i / 7) % 7) as f32, ((i / 49) % 7) as f32]).collect();
        let tree = KdTree::new(&grid);
        let mut out = Vec::new();
        for q in [[3.0, 3.0, 3.0], [0.5, 0.5, 0.5], [6.0, 0.0, 2.5]] {
            let mut brute: Vec<(u32, f32)> = grid.iter().enumerate().map(|(i, p)| (i as u32, dist2(q, *p))).collect();
            brute.sort_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
            assert_eq!(tree.nearest(q), Some(brute[0]));
            for k in [1, 5, 17] {
                tree.k_nearest(q, k, &mut out);
                assert_eq!(out, brute[..k].to_vec(), "{q:?} k {k}");
            }
        }
    }

    #[test]
    fn small_and_empty_sets() {
        assert_eq!(KdTree::new(&[]).nearest([0.0; 3]), None);
        let tree = KdTree::new(&[[1.0, 0.0, 0.0], [0.0, 2.0, 0.0]]);
        let mut out = Vec::new();
        tree.k_nearest([0.0; 3], 5, &mut out);
        assert_eq!(out, vec![(0, 1.0), (1, 4.0)]);
    }
}
