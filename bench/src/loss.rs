//! `rhpipe bench loss`: the training loss of every registered method's predictions
//! (L_rend, forward only: `rhpipe_stages::train::registration_losses`) beside their
//! ground-truth error — which registrations the loss the network is trained on prefers.

use rhpipe_engine::Engine;
use rhpipe_reghead::TrainConfig;
use rhpipe_stages::register::Score;
use std::collections::BTreeMap;

/// Random splat cameras per target (a training step draws `train.views`, 2): more views
/// than a step's, for a measure rather than a gradient.
const VIEWS: usize = 8;

/// One method's registration of a target: (method, loss, GT error, L_surface).
type Scored<'a> = (&'a str, f64, Option<f32>, f64);

/// Per method: the sums of its terms and how often it was lowest.
#[derive(Default)]
struct Tally {
    rgb: f64,
    seg: f64,
    lpips: Option<f64>,
    surface: f64,
    total: f64,
    gt: (f64, usize),
    lowest_loss: usize,
    lowest_gt: usize,
}

/// `rhpipe bench loss [key=value ...]`: runs the DAG up to `register` (the fixture and its
/// `register.methods` by default), then scores every target's registrations with the
/// `train:` section's L_rend (its splat size, N, target samples, λs; LPIPS with
/// `train.lpips_weights`), every method under the same draws.
pub fn bench_loss(engine: &Engine) -> anyhow::Result<()> {
    engine.run(&rhpipe_engine::RunOptions { target: Some("register".into()), ..Default::default() })?;
    let train: TrainConfig = engine.tree().section("train")?;
    let (register, align, voxelize) =
        (engine.read_output("register")?, engine.read_output("align")?, engine.read_output("voxelize")?);
    let neutral = &engine.config().vocabulary.neutral;
    let losses =
        rhpipe_stages::train::registration_losses(&register, &align, &voxelize, &train, VIEWS, train.seed, neutral)?;
    let gt: BTreeMap<(&str, &str, &str), Option<f32>> =
        Score::read(&register)?.into_iter().map(|s| ((s.identity, s.expression, s.method), s.gt_error)).collect();
    // Per target, its methods' (loss, GT error, L_surface); only targets every method
    // registered.
    let mut targets: BTreeMap<(&str, &str), Vec<Scored>> = BTreeMap::new();
    for l in &losses {
        let error = gt.get(&(l.identity.as_str(), l.expression.as_str(), l.method.as_str())).copied().flatten();
        targets.entry((&l.identity, &l.expression)).or_default().push((&l.method, l.total, error, l.surface));
    }
    let methods: std::collections::BTreeSet<&str> = losses.iter().map(|l| l.method.as_str()).collect();
    targets.retain(|_, m| m.len() == methods.len());
    let mut tallies: BTreeMap<&str, Tally> = methods.iter().map(|m| (*m, Tally::default())).collect();
    for l in losses.iter().filter(|l| targets.contains_key(&(l.identity.as_str(), l.expression.as_str()))) {
        let t = tallies.entry(&l.method).or_default();
        t.rgb += l.rgb;
        t.seg += l.seg;
        t.total += l.total;
        t.surface += l.surface;
        t.lpips = l.lpips.map(|v| t.lpips.unwrap_or(0.0) + v);
    }
    let (mut agree, mut pairs) = (0usize, 0usize);
    // Per pair of methods (a, b), a before b by name: the targets where a's loss, GT error and
    // L_surface are below b's.
    let mut head_to_head: BTreeMap<(&str, &str), [usize; 3]> = BTreeMap::new();
    for scored in targets.values() {
        let lowest = |key: &dyn Fn(&Scored) -> f64| scored.iter().min_by(|a, b| key(a).total_cmp(&key(b))).map(|m| m.0);
        if let Some(m) = lowest(&|m| m.1) {
            tallies.entry(m).or_default().lowest_loss += 1;
        }
        if scored.iter().all(|m| m.2.is_some()) {
            if let Some(m) = lowest(&|m| m.2.map_or(f64::INFINITY, f64::from)) {
                tallies.entry(m).or_default().lowest_gt += 1;
            }
            for (i, a) in scored.iter().enumerate() {
                for b in &scored[i + 1..] {
                    let (Some(ga), Some(gb)) = (a.2, b.2) else { continue };
                    pairs += 1;
                    agree += usize::from((a.1 < b.1) == (ga < gb));
                    let (first, second) = if a.0 < b.0 { (a, b) } else { (b, a) };
                    let tally = head_to_head.entry((first.0, second.0)).or_default();
                    tally[0] += usize::from(first.1 < second.1);
                    tally[1] += usize::from(first.2 < second.2);
                    tally[2] += usize::from(first.3 < second.3);
                }
            }
        }
        for (method, _, error, _) in scored {
            if let (Some(t), Some(e)) = (tallies.get_mut(method), error) {
                t.gt.0 += f64::from(*e);
                t.gt.1 += 1;
            }
        }
    }
    let n = targets.len().max(1) as f64;
    println!(
        "loss benchmark: the training loss forward only (L_rend: {}² splats, N = {} neutral points, {} target samples, λ_seg {}{}; λ_surface {}), {VIEWS} random views per target, the same draws for every method; {} targets registered by every method ({})",
        train.image_size,
        train.queries,
        train.target_points,
        train.lambda_seg,
        train.lpips_weights.as_ref().map(|_| format!(", λ_lpips {}", train.lambda_lpips)).unwrap_or_default(),
        train.lambda_surface,
        targets.len(),
        methods.iter().copied().collect::<Vec<_>>().join(", ")
    );
    println!(
        "{:<12} {:>10} {:>10} {:>10} {:>10} {:>10} {:>10} {:>13} {:>13}",
        "method", "rgb", "seg", "lpips", "surface", "loss", "GT error", "lowest loss", "lowest GT"
    );
    for (method, t) in &tallies {
        let lpips = t.lpips.map(|v| format!("{:.6}", v / n)).unwrap_or_else(|| "-".into());
        let gt = if t.gt.1 > 0 { format!("{:.5}", t.gt.0 / t.gt.1 as f64) } else { "-".into() };
        println!(
            "{method:<12} {:>10.6} {:>10.6} {lpips:>10} {:>10.6} {:>10.6} {gt:>10} {:>13} {:>13}",
            t.rgb / n,
            t.seg / n,
            t.surface / n,
            t.total / n,
            t.lowest_loss,
            t.lowest_gt
        );
    }
    for ((a, b), [loss, gt, surface]) in &head_to_head {
        println!(
            "{a} below {b}: the loss on {loss} of {} targets, GT error on {gt}, L_surface on {surface}",
            targets.len()
        );
    }
    if pairs > 0 {
        println!(
            "the loss orders {agree} of {pairs} pairs of one target's registrations as the GT error does ({:.0}%)",
            100.0 * agree as f64 / pairs as f64
        );
    }
    Ok(())
}
