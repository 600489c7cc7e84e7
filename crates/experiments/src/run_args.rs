//! The options every table run takes (`skyhook experiment table1 | table2 | use-cases |
//! magnetic`): what to fly, where to write it, and the ablations' switches.

use std::path::{Path, PathBuf};

use skyhook_planner::reference::PathShape;

use crate::training::TrainingData;
use crate::trial::{Method, Sabotage};

#[derive(clap::Args, Debug, Clone)]
pub struct RunArgs {
    /// The CI check, in a fraction of the time: the circle only. Table I: the paper's data
    /// and models, latent (adapting and with z held at the prior), history and PID; fails
    /// unless adaptation pays, the learned planners beat PID, the latent posteriors separate
    /// and at most one latent trial per cell fails. Table II and the use cases: small models
    /// briefly trained on a few minutes per cable.
    #[arg(long)]
    pub quick: bool,
    /// Output directory [default: results/<table>, results/<table>-quick].
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Seed of the training data, the training and the trials; also the lab's drone and
    /// webcam (seed N flies drone N of the scenario: its `drone_seed` and `camera_seed` + N).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Trials per cell [default: Table I 5, Table II 5 (quick 2), use cases 3 (quick 1),
    /// magnetic 20 (quick 2)].
    #[arg(long)]
    pub trials: Option<usize>,
    /// Flights (and trainings) run at once.
    #[arg(long, default_value_t = 2)]
    pub jobs: usize,
    /// Keep checkpoints an earlier run left in the output directory, when their settings match.
    #[arg(long)]
    pub reuse_models: bool,
    /// Fly the checkpoints in this directory instead of collecting training flights and
    /// training: `<model>.skm` for each learned method flown (`latent.skm` for latent and
    /// latent-prior, `history.skm`, `known.skm`, `mbrl.skm`), as `skyhook train --out` writes
    /// them. The run collects and trains nothing; the options that change a training are
    /// refused beside it.
    #[arg(
        long,
        value_name = "DIR",
        conflicts_with_all = [
            "reuse_models",
            "rescore",
            "on_policy_trials",
            "rollout_loss_steps",
            "latent_kl_weight",
            "latent_posterior_std_floor",
            "dynamics_variable_history",
        ]
    )]
    pub models: Option<PathBuf>,
    /// Score the flights an earlier run left in the output directory (flights/*.json) instead
    /// of flying them: the table, the paired statistics and the figures again after a change
    /// to the scoring or the report. Neither collects nor trains; every flight must be there.
    #[arg(long)]
    pub rescore: bool,
    /// Also copy the table and the figures here (docs/results/<table> for the results page).
    #[arg(long)]
    pub publish: Option<PathBuf>,
    /// Only these methods (comma-separated: latent, latent-prior, known, mbrl, history, pid, oracle).
    #[arg(long, value_delimiter = ',')]
    pub methods: Option<Vec<Method>>,
    /// Only these paths (comma-separated: circle, square, figure8).
    #[arg(long, value_delimiter = ',')]
    pub paths: Option<Vec<PathShape>>,
    /// Fly these cable lengths, centimetres (comma-separated), instead of the table's: for
    /// Table II, `14,21,27,36` adds cables shorter and longer than any in training (18-30 cm)
    /// beside the paper's interpolation columns. The training data stay the table's.
    #[arg(long, value_delimiter = ',', value_name = "CM", value_parser = clap::value_parser!(u32).range(2..=200))]
    pub test_cables_cm: Option<Vec<u32>>,
    /// Past steps the known and latent models see, instead of their default (an ablation).
    #[arg(long)]
    pub dynamics_variable_history: Option<usize>,
    /// Weight of the KL term in the latent model's meta-training, instead of the paper's 1
    /// (`skyhook train --kl-weight`; an ablation: larger keeps the tasks near the prior).
    #[arg(long, value_name = "WEIGHT")]
    pub latent_kl_weight: Option<f64>,
    /// A floor on the latent model's task posteriors' σ in meta-training (`skyhook train
    /// --posterior-std-floor`; an ablation: the network sees a band of z around each task).
    #[arg(long, value_name = "SIGMA")]
    pub latent_posterior_std_floor: Option<f64>,
    /// CEM settings for every model-based planner and the oracle, instead of the paper's
    /// (TOML, as `skyhook-planner --cem`; an ablation).
    #[arg(long)]
    pub cem: Option<PathBuf>,
    /// The lab the training flights and the trials fly: `realistic` (the delays and noise
    /// measured on a real Tello and webcam), `simple` (the first, gentler lab) or a scenario
    /// file. A run in another lab than `realistic` is written to results/<table>-<lab>.
    #[arg(long, default_value = "realistic")]
    pub scenario: String,
    /// What the models are trained on: `tracked`, flights through the renderer and vision as
    /// `skyhook collect` flies them (what a Tello user has), or `exact`, the camera's exact
    /// projection (an ablation; written to results/<table>-exact).
    #[arg(long, value_enum, default_value_t = TrainingData::Tracked)]
    pub training_data: TrainingData,
    /// Break the adapting methods on purpose, to see the checks fail: `posterior-at-prior`
    /// (the planner ignores the adapter's posterior) or `adapter-dead` (no adapter runs).
    #[arg(long, value_enum)]
    pub sabotage: Option<Sabotage>,
    /// An argument for every flight's adapter, appended to its command line (an ablation;
    /// repeat for several: `--adapter-arg=--settle-transitions=8`).
    #[arg(long = "adapter-arg", allow_hyphen_values = true)]
    pub adapter_args: Vec<String>,
    /// Audit every plan of the model-based planners and the oracle on the simulator's
    /// physics (`skyhook-planner --audit-out`): flights/*.audit.jsonl beside each flight,
    /// for `skyhook experiment gap`. The flights fly as without it.
    #[arg(long)]
    pub audit: bool,
    /// One on-policy round before the test flights (PETS' loop; an ablation, the paper trains
    /// once on its pilot's flights): every learned method flies the circle, square and
    /// figure-8 with each training cable on this many seeds of its own (from 1000 × seed +
    /// 500, never a test trial's), and its model is trained again on the table's data plus
    /// its own flights. The round-0 models stay in models/round0/, the flights in on-policy/.
    #[arg(long, value_name = "TRIALS", value_parser = clap::value_parser!(u64).range(1..))]
    pub on_policy_trials: Option<u64>,
    /// Train every learned model on rollouts of this many control steps, its own predictions
    /// fed back (`skyhook train --rollout-steps`; an ablation, the paper's loss is one step).
    #[arg(long, value_name = "STEPS", value_parser = clap::value_parser!(u64).range(2..=50))]
    pub rollout_loss_steps: Option<u64>,
}

impl RunArgs {
    /// The output directory's name for table `base`: the lab and the training data appended
    /// when they are not the defaults.
    pub(crate) fn run_name(&self, base: &str) -> String {
        let mut name = base.to_owned();
        if self.scenario != "realistic" {
            let lab = Path::new(&self.scenario)
                .file_stem()
                .and_then(|s| s.to_str())
                .unwrap_or("lab");
            name += &format!("-{lab}");
        }
        if self.training_data == TrainingData::Exact {
            name += "-exact";
        }
        if self.on_policy_trials.is_some() {
            name += "-on-policy";
        }
        if let Some(k) = self.rollout_loss_steps {
            name += &format!("-rollout{k}");
        }
        if self.quick {
            name += "-quick";
        }
        name
    }
}
