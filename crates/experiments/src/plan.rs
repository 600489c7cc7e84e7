//! What one run flies: its methods, courses, cables and trials, the training data and model
//! size, the paper's figures it is set beside and the orderings it checks. The tables' and the
//! pick-up task's plans, and every run's flight specs from its plan.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use skyhook_planner::reference::PathShape;

use crate::report::{self, cm, PaperCell};
use crate::run_args::RunArgs;
use crate::task::{PickupTask, PICKUP_CABLE_M};
use crate::training::DataPlan;
use crate::trial::{Course, FlightSpec, Method};

/// What one run does.
pub(crate) struct Plan {
    pub(crate) name: String,
    pub(crate) title: String,
    pub(crate) data: DataPlan,
    pub(crate) small_models: bool,
    pub(crate) latent_dim: usize,
    pub(crate) methods: Vec<Method>,
    pub(crate) courses: Vec<Course>,
    pub(crate) test_cables_m: Vec<f64>,
    pub(crate) trials: usize,
    pub(crate) paper: fn(Method) -> Option<[PaperCell; 6]>,
    /// The paper's two cable lengths of the table, cm.
    pub(crate) paper_cables_cm: [u32; 2],
    /// (better, worse) orderings the paper claims; a quick run fails unless they hold.
    pub(crate) claims: Vec<(Method, Method)>,
    /// Orderings shown column by column but not part of the verdict (the quick check's
    /// latent against history, within the trials' noise of each other: docs/RESULTS.md).
    pub(crate) shown: Vec<(Method, Method)>,
    /// The quick check's further conditions on the latent method: its posteriors for the two
    /// cables separate and leave the prior, and at most this many trials of a cell fail.
    pub(crate) latent_checks: Option<usize>,
}

/// Control ticks allowed for reaching a path's first waypoint (15 s).
pub(crate) const LEAD_IN_TICKS: u64 = 60;
/// Minutes of flight per cable for 8,000 transitions at 4 Hz (16,000 for two cables).
const PAPER_MINUTES_PER_CABLE: f64 = 8000.0 * 0.25 / 60.0;

/// The paper's three paths, or the circle alone for a quick run.
fn paper_paths(quick: bool) -> Vec<Course> {
    let shapes = if quick {
        vec![PathShape::Circle]
    } else {
        vec![PathShape::Circle, PathShape::Square, PathShape::Figure8]
    };
    shapes.into_iter().map(Course::Path).collect()
}

/// The tables there are.
#[derive(Debug, Clone, Copy)]
pub(crate) enum TableKind {
    One,
    Two,
    UseCases,
}

/// A target moving across the view for 25 s: held 3 s at (0.5, 0.4), then a Lissajous
/// sweep (12 s across, 8 s up and down) at the mean size.
fn moving_target() -> Course {
    use skyhook_planner::reference::MEAN_AREA_FRAC;
    let positions = (0..100)
        .map(|k| {
            let t = (k as f64 - 12.0).max(0.0) * 0.25;
            let tau = std::f64::consts::TAU;
            skyhook_msgs::PayloadState {
                u_frac: 0.5 + 0.25 * (tau * t / 12.0).sin(),
                v_frac: 0.4 + 0.1 * (tau * t / 8.0).sin(),
                area_frac: MEAN_AREA_FRAC,
            }
        })
        .collect();
    Course::MovingTarget {
        name: "moving-target".into(),
        positions,
    }
}

/// The authors' `obstacle` path: across the view at constant height while the blob grows from
/// 0.0006 to 0.0017 of the image and back (the payload passes in front of an obstacle), 60
/// waypoints (15 s).
fn obstacle() -> Course {
    let waypoints = (0..60)
        .map(|k| {
            let x = k as f64 / 59.0;
            let bump = (std::f64::consts::PI * x).sin().powi(2);
            skyhook_msgs::PayloadState {
                u_frac: 0.3 + 0.4 * x,
                v_frac: 0.5,
                area_frac: 0.0006 + (0.0017 - 0.0006) * bump,
            }
        })
        .collect();
    Course::Waypoints {
        name: "obstacle".into(),
        waypoints,
    }
}

/// Table I's training flights: 18 and 30 cm, 8,000 transitions each (quick runs too).
fn table1_data(args: &RunArgs) -> DataPlan {
    // The quick run keeps the paper's amount: the data decide latent against history (with
    // 60% of it, in the simple lab, latent beat history on the circle for 1 of 3 data seeds:
    // docs/RESULTS.md).
    let minutes = PAPER_MINUTES_PER_CABLE;
    DataPlan {
        flights: vec![(0.18, minutes), (0.30, minutes)],
        seed: args.seed,
        source: args.training_data,
    }
}

impl Plan {
    /// The plan of table `which`, narrowed to the methods, paths and cables asked for.
    pub(crate) fn table(which: TableKind, args: &RunArgs) -> anyhow::Result<Self> {
        let mut plan = match which {
            TableKind::One => Self::table1(args),
            TableKind::Two => Self::table2(args),
            TableKind::UseCases => Self::use_cases(args),
        };
        if let Some(methods) = &args.methods {
            plan.methods = methods.clone();
            plan.claims
                .retain(|(a, b)| methods.contains(a) && methods.contains(b));
        }
        if let Some(paths) = &args.paths {
            plan.courses
                .retain(|c| c.shape().is_some_and(|s| paths.contains(&s)));
        }
        if let Some(cables) = &args.test_cables_cm {
            anyhow::ensure!(
                !cables.is_empty(),
                "--test-cables-cm needs at least one length"
            );
            plan.test_cables_m = cables.iter().map(|&c| f64::from(c) / 100.0).collect();
        }
        Ok(plan)
    }

    /// The use cases: the moving target and the obstacle path with 18 and 30 cm cables.
    fn use_cases(args: &RunArgs) -> Self {
        let quick = args.quick;
        Plan {
            name: args.run_name("use-cases"),
            title: "Use cases: a moving target and a path around an obstacle (simulation)".into(),
            data: table1_data(args),
            small_models: quick,
            latent_dim: 1,
            methods: if quick {
                vec![Method::Latent, Method::Pid]
            } else {
                vec![Method::Latent, Method::History, Method::Pid, Method::Oracle]
            },
            courses: vec![moving_target(), obstacle()],
            test_cables_m: vec![0.18, 0.30],
            trials: args.trials.unwrap_or(if quick { 1 } else { 3 }),
            paper: |_| None,
            paper_cables_cm: [18, 30],
            claims: vec![],
            shown: vec![],
            latent_checks: None,
        }
    }

    /// Table I: every method on the three paths with the 18 and 30 cm cables.
    fn table1(args: &RunArgs) -> Self {
        let quick = args.quick;
        Plan {
            name: args.run_name("table1"),
            title: "Table I: average pixel tracking error (simulation)".into(),
            data: table1_data(args),
            // The paper's model size even for the quick check: with 3x128 models the
            // latent controller lost the payload in 2 of 10 circle trials on data seed 2
            // and lost to its own no-adaptation self (docs/RESULTS.md, the quick check).
            small_models: false,
            latent_dim: 1,
            methods: if quick {
                vec![
                    Method::Latent,
                    Method::LatentPrior,
                    Method::History,
                    Method::Pid,
                ]
            } else {
                vec![
                    Method::Latent,
                    Method::Known,
                    Method::Mbrl,
                    Method::History,
                    Method::Pid,
                    Method::Oracle,
                ]
            },
            courses: paper_paths(quick),
            test_cables_m: vec![0.18, 0.30],
            // Single trials differ by ±2 px, about as much as the methods do: with
            // fewer than 5 the verdict turns on one trial (docs/RESULTS.md).
            trials: args.trials.unwrap_or(5),
            paper: report::paper_table1,
            paper_cables_cm: [18, 30],
            claims: if quick {
                // Adaptation must pay (latent beats the same model at the prior), and the
                // learned planners beat the PID.
                vec![
                    (Method::Latent, Method::LatentPrior),
                    (Method::Latent, Method::Pid),
                    (Method::History, Method::Pid),
                ]
            } else {
                vec![
                    (Method::Latent, Method::History),
                    (Method::History, Method::Pid),
                ]
            },
            shown: if quick {
                vec![(Method::Latent, Method::History)]
            } else {
                vec![]
            },
            // At most 1 of 5 latent trials may fail in a quick run's cell.
            latent_checks: quick.then_some(1),
        }
    }

    /// Table II: latent and history at 21 and 27 cm, trained with a little 24 cm data.
    fn table2(args: &RunArgs) -> Self {
        let quick = args.quick;
        let (main, extra) = if quick {
            (3.0, 1.0)
        } else {
            (PAPER_MINUTES_PER_CABLE, 5.0)
        };
        Plan {
            name: args.run_name("table2"),
            title: "Table II: generalisation to 21 cm and 27 cm (simulation)".into(),
            data: DataPlan {
                flights: vec![(0.18, main), (0.30, main), (0.24, extra)],
                seed: args.seed,
                source: args.training_data,
            },
            small_models: quick,
            latent_dim: 3,
            methods: vec![Method::Latent, Method::History],
            courses: paper_paths(quick),
            test_cables_m: vec![0.21, 0.27],
            trials: args.trials.unwrap_or(if quick { 2 } else { 5 }),
            paper: report::paper_table2,
            paper_cables_cm: [21, 27],
            claims: vec![(Method::Latent, Method::History)],
            shown: vec![],
            latent_checks: None,
        }
    }

    /// The pick-up task's plan: the task's mission with its cable, 20 trials (2 quick) of
    /// latent, history and PID (latent alone quick), or the methods asked for.
    pub(crate) fn pickup(args: &RunArgs, task: &PickupTask) -> Self {
        let quick = args.quick;
        let mut plan = Plan {
            name: args.run_name("magnetic"),
            title: "The pick-up task (simulation)".into(),
            data: table1_data(args),
            small_models: quick,
            latent_dim: 1,
            methods: if quick {
                vec![Method::Latent]
            } else {
                vec![Method::Latent, Method::History, Method::Pid]
            },
            courses: vec![Course::Mission(Box::new(task.clone()))],
            test_cables_m: vec![PICKUP_CABLE_M],
            trials: args.trials.unwrap_or(if quick { 2 } else { 20 }),
            paper: |_| None,
            paper_cables_cm: [18, 30],
            claims: vec![],
            shown: vec![],
            latent_checks: None,
        };
        if let Some(methods) = &args.methods {
            plan.methods = methods.clone();
        }
        plan
    }

    /// Every flight of the run, in order: each method, course, cable and trial, the same
    /// seeds for every method ([`trial_seed`]), flown in `scenario` with the lab's PID gains
    /// and logged under `flights_dir`.
    pub(crate) fn flight_specs(
        &self,
        args: &RunArgs,
        model_of: &BTreeMap<Method, PathBuf>,
        scenario: &Path,
        pid: Option<&PathBuf>,
        flights_dir: &Path,
    ) -> Vec<FlightSpec> {
        let mut specs = Vec::new();
        for &method in &self.methods {
            for course in &self.courses {
                for &cable in &self.test_cables_m {
                    for trial in 0..self.trials {
                        let seed = trial_seed(args.seed, trial);
                        specs.push(FlightSpec {
                            method,
                            course: course.clone(),
                            cable_length_m: cable,
                            seed,
                            model: model_of.get(&method).cloned(),
                            cem: args.cem.clone(),
                            lead_in_ticks: LEAD_IN_TICKS,
                            scenario: Some(scenario.to_path_buf()),
                            pid: pid.cloned(),
                            sabotage: args.sabotage,
                            adapter_args: args.adapter_args.clone(),
                            audit: args.audit,
                            log: flights_dir.join(log_name(method, course, cable, seed)),
                        });
                    }
                }
            }
        }
        specs
    }
}

/// The test trials' seeds: `1000 × data seed + 100 + trial`, the same for every method (an
/// on-policy round's flights start at `+ 500`).
pub(crate) fn trial_seed(data_seed: u64, trial: usize) -> u64 {
    1000 * data_seed + 100 + trial as u64
}

/// A flight's log file name; its record is the same name with `.json`.
fn log_name(method: Method, course: &Course, cable_m: f64, seed: u64) -> String {
    match course {
        Course::Mission(_) => format!("{}-pickup-seed{seed}.log", method.name()),
        _ => format!(
            "{}-{}-{}cm-seed{seed}.log",
            method.name(),
            course.name(),
            cm(cable_m)
        ),
    }
}
