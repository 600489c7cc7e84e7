//! `skyhook-model`: the learned dynamics of the paper, "Model-Based Meta-Reinforcement
//! Learning for Flight with Suspended Payloads" (Belkhale et al., RA-L 2021), on burn.
//!
//! - [`spec`]: the variants (plain MBRL, history, known and latent dynamics variable) and the
//!   one input layout they share;
//! - [`net`]: the probabilistic ensemble as batched matrix products (burn, for training);
//! - [`frozen`]: the trained ensemble on plain f32 matrices, for prediction and inference
//!   (its dense layers in `skyhook-dense`, on AVX2 + FMA where the CPU has them);
//! - [`rollout`]: particles carried through the ensemble step by step, as the planner scores;
//! - [`train`]: maximum likelihood and the meta-training ELBO; [`multi_step`]: the same
//!   rolled out several steps on the model's own predictions (an ablation);
//! - [`inference`]: test-time inference of q(z) with θ frozen, by steps or until a deadline;
//! - [`checkpoint`]: saved models with their variant, normalisation and training summary;
//! - [`dataset`], [`npz`]: per-task recordings of (s, a, s') as `.npz` files;
//! - [`eval`]: one- and multi-step prediction error.

pub mod checkpoint;
pub mod dataset;
pub mod error;
pub mod eval;
pub mod features;
// `frozen` calls `gemm` on raw pointers, each call with its SAFETY argument (the workspace
// denies unsafe code elsewhere).
#[allow(unsafe_code)]
pub mod frozen;
pub mod inference;
pub mod model;
pub mod multi_step;
pub mod net;
pub mod normalize;
pub mod npz;
pub mod rollout;
pub mod spec;
pub mod task_posteriors;
pub mod train;
pub mod train_options;

pub use dataset::{Dataset, Recording, RecordingWriter, Step, TaskLabel};
pub use error::ModelError;
pub use model::{DynamicsModel, Posterior, Prediction};
pub use rollout::Rollout;
pub use skyhook_dense::Kernel;
pub use spec::{ModelConfig, Variant};
pub use train::{train, EpochReport, TrainConfig, TrainDevice};
