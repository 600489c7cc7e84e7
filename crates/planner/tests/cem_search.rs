//! The cross-entropy search itself, on costs known in closed form (no model): what the kept
//! elites guarantee, what the next tick starts from, and which sequence a plan returns.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use skyhook_planner::mpc::{optimise, CemConfig, CemSolution, WarmStart};

/// The sequence every test cost is centred on (m/s per step, within the ±0.8 bound).
const TARGET: [f64; 3] = [0.5, -0.3, 0.2];

/// Squared distance of one step to `TARGET`.
fn off_target(a: &[f64; 3]) -> f64 {
    a.iter().zip(TARGET).map(|(x, t)| (x - t) * (x - t)).sum()
}

/// Squared distance of each step to `TARGET`, summed over the horizon.
fn bowl(candidates: &[[f64; 3]], cost: &mut [f64], h: usize) {
    for (seq, c) in candidates.chunks_exact(h).zip(cost.iter_mut()) {
        *c += seq.iter().map(off_target).sum::<f64>();
    }
}

/// Per step, the squared distance to `TARGET` within 0.15 m/s of it and 1 beyond: a flat
/// plateau with a well, where a refit can lose the one good sequence a draw found.
fn wells(candidates: &[[f64; 3]], cost: &mut [f64], h: usize) {
    for (seq, c) in candidates.chunks_exact(h).zip(cost.iter_mut()) {
        *c += seq
            .iter()
            .map(|a| (off_target(a) / (0.15 * 0.15)).min(1.0))
            .sum::<f64>();
    }
}

type Cost = fn(&[[f64; 3]], &mut [f64], usize);

/// One tick of CEM on the bowl: the plan and, per iteration, the candidates and their costs.
type Scored = Vec<(Vec<[f64; 3]>, Vec<f64>)>;

fn tick(
    config: &CemConfig,
    warm: &mut Option<WarmStart>,
    seed: u64,
) -> (skyhook_planner::mpc::Plan, Scored) {
    tick_on(bowl, config, warm, seed)
}

fn tick_on(
    cost_fn: Cost,
    config: &CemConfig,
    warm: &mut Option<WarmStart>,
    seed: u64,
) -> (skyhook_planner::mpc::Plan, Scored) {
    let mut scored = Vec::new();
    let h = config.horizon;
    let plan = optimise(
        config,
        warm,
        &mut ChaCha8Rng::seed_from_u64(seed),
        |candidates, cost| {
            cost_fn(candidates, cost, h);
            scored.push((candidates.to_vec(), cost.to_vec()));
            Ok::<(), ()>(())
        },
    )
    .unwrap();
    (plan, scored)
}

fn paper(keep_elites: bool) -> CemConfig {
    CemConfig {
        keep_elites,
        ..CemConfig::default()
    }
}

fn best(costs: &[f64]) -> f64 {
    costs.iter().copied().fold(f64::INFINITY, f64::min)
}

#[test]
fn kept_elites_make_each_iteration_at_least_as_good_as_the_last() {
    let mut plain_got_worse = 0;
    for seed in 0..20 {
        for keep in [true, false] {
            let (_, scored) = tick_on(wells, &paper(keep), &mut None, seed);
            assert_eq!(scored.len(), 3, "the paper's 3 iterations");
            let bests: Vec<f64> = scored.iter().map(|(_, c)| best(c)).collect();
            let monotone = bests.windows(2).all(|w| w[1] <= w[0]);
            if keep {
                // The elites are scored again, identically: the best can only improve.
                assert!(monotone, "seed {seed}: {bests:?}");
            } else if !monotone {
                plain_got_worse += 1;
            }
        }
    }
    // Not a property of any CEM: plain CEM loses its best sequence to the refit now and then.
    assert!(plain_got_worse > 0, "plain CEM never got worse in 20 ticks");
    println!("plain CEM got worse from one iteration to the next in {plain_got_worse} of 20 ticks");
}

#[test]
fn the_next_tick_starts_from_the_last_elites_shifted_by_a_step() {
    let config = paper(true);
    let h = config.horizon;
    let mut warm = None;
    let (_, first) = tick(&config, &mut warm, 1);
    let (candidates, costs) = first.last().unwrap();
    let mut order: Vec<usize> = (0..costs.len()).collect();
    order.sort_by(|a, b| costs[*a].total_cmp(&costs[*b]));
    let (_, second) = tick(&config, &mut warm, 2);
    let opening = &second[0].0;
    for e in &order[..config.elites] {
        let elite = &candidates[e * h..(e + 1) * h];
        let mut shifted = elite[1..].to_vec();
        shifted.push([0.0; 3]);
        assert!(
            opening.chunks_exact(h).any(|c| c == shifted.as_slice()),
            "elite {elite:?} not among the next tick's first candidates"
        );
    }
    // Without keep_elites the next tick's first candidates are all fresh draws.
    let mut warm = None;
    let (_, first) = tick(&paper(false), &mut warm, 1);
    let (_, second) = tick(&paper(false), &mut warm, 2);
    let previous = &first.last().unwrap().0;
    let shifted_previous: Vec<Vec<[f64; 3]>> = previous
        .chunks_exact(h)
        .map(|c| c[1..].iter().copied().chain([[0.0; 3]]).collect())
        .collect();
    assert!(second[0]
        .0
        .chunks_exact(h)
        .all(|c| !shifted_previous.iter().any(|p| p.as_slice() == c)));
}

#[test]
fn the_last_iteration_scores_the_mean_it_starts_from() {
    let warm_sequence = vec![
        [0.1, 0.2, 0.3],
        [0.4, 0.5, 0.6],
        [0.7, 0.8, -0.1],
        [0.0; 3],
        [0.2; 3],
    ];
    let config = CemConfig {
        iterations: 1,
        ..paper(true)
    };
    let mut warm = Some(WarmStart::from_sequence(&warm_sequence));
    let (_, scored) = tick(&config, &mut warm, 3);
    let mut shifted = warm_sequence[1..].to_vec();
    shifted.push([0.0; 3]);
    assert!(scored[0]
        .0
        .chunks_exact(config.horizon)
        .any(|c| c == shifted.as_slice()));
}

#[test]
fn a_plan_returns_the_elite_mean_or_the_best_candidate_as_asked() {
    let h = CemConfig::default().horizon;
    // Best candidate: exactly the lowest-cost candidate of the last iteration.
    let config = CemConfig {
        solution: CemSolution::BestCandidate,
        ..paper(true)
    };
    let (plan, scored) = tick(&config, &mut None, 4);
    let (candidates, costs) = scored.last().unwrap();
    let i = (0..costs.len())
        .min_by(|a, b| costs[*a].total_cmp(&costs[*b]))
        .unwrap();
    assert_eq!(plan.sequence, candidates[i * h..(i + 1) * h].to_vec());
    assert_eq!(plan.predicted_cost, best(costs));

    // Elite mean: the mean of the last iteration's 10 best, step by step.
    let config = paper(false);
    let (plan, scored) = tick(&config, &mut None, 4);
    let (candidates, costs) = scored.last().unwrap();
    let mut order: Vec<usize> = (0..costs.len()).collect();
    order.sort_by(|a, b| costs[*a].total_cmp(&costs[*b]));
    for (t, planned) in plan.sequence.iter().enumerate() {
        for (k, planned) in planned.iter().enumerate() {
            let mean = order[..config.elites]
                .iter()
                .map(|e| candidates[e * h + t][k])
                .sum::<f64>()
                / config.elites as f64;
            assert!((planned - mean).abs() < 1e-12);
        }
    }
    // Three iterations on the bowl improve on where they started (the zero sequence).
    let cost_of = |seq: &[[f64; 3]]| {
        let mut c = [0.0];
        bowl(seq, &mut c, h);
        c[0]
    };
    assert!(
        cost_of(&plan.sequence) < cost_of(&vec![[0.0; 3]; h]),
        "{:?}",
        plan.sequence
    );
}
