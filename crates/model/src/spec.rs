//! What a model takes in: the variant, its input layout and the one function that turns a
//! step (and what came before it) into a model input row, for training and at run time alike.

use serde::{Deserialize, Serialize};

use crate::dataset::{ACTION_DIM, STATE_DIM};

/// The paper's model variants (its Table I rows), one code path.
#[derive(Serialize, Deserialize, Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[serde(rename_all = "lowercase")]
pub enum Variant {
    /// Plain MBRL: p(s' | s, a).
    Mbrl,
    /// MBRL with history: p(s' | s, a, past states and actions).
    History,
    /// Known dynamics variable: p(s' | s, a, z) with z the task's cable length, normalised.
    Known,
    /// Latent dynamics variable: p(s' | s, a, z) with z inferred (the paper's method).
    Latent,
}

impl Variant {
    pub const ALL: [Variant; 4] = [
        Variant::Mbrl,
        Variant::History,
        Variant::Known,
        Variant::Latent,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Variant::Mbrl => "mbrl",
            Variant::History => "history",
            Variant::Known => "known",
            Variant::Latent => "latent",
        }
    }
}

impl std::fmt::Display for Variant {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Variant {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Variant::ALL
            .into_iter()
            .find(|v| v.name() == s)
            .ok_or_else(|| format!("unknown variant {s:?} (mbrl, history, known, latent)"))
    }
}

/// Past steps the known and latent variants see by default (see [`ModelConfig::paper`]).
pub const DYNAMICS_VARIABLE_HISTORY: usize = 8;

/// Shape of the network and its inputs.
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq)]
pub struct ModelConfig {
    pub variant: Variant,
    /// Earlier (state, action) pairs in the input; the paper's history baseline uses 8.
    pub history_steps: usize,
    /// Dimension of the latent z (latent variant only).
    pub latent_dim: usize,
    /// Ensemble members.
    pub members: usize,
    pub hidden_width: usize,
    pub hidden_layers: usize,
    /// Learn the soft log-variance bounds (PETS) or keep them fixed (mbrl-lib's default).
    pub learn_logvar_bounds: bool,
    pub max_logvar_init: f64,
    pub min_logvar_init: f64,
}

impl ModelConfig {
    /// The paper's configuration for `variant`: 5 members of 4×200 swish, a 1-D latent, a
    /// history of 8 for the history baseline, none for plain MBRL.
    ///
    /// The known and latent variants see the last [`DYNAMICS_VARIABLE_HISTORY`] (8) steps too,
    /// as many as the history baseline, so that "latent" is "history" plus z. The paper writes
    /// p(s' | s, a, z); the authors' released latent configuration conditions on 10 past steps
    /// as well. The payload's image position alone is not a Markov state (the drone's velocity
    /// and the swing are hidden): measured on sim flights without any history the latent does
    /// not separate 18 cm from 30 cm cables (task means −0.00 and 0.02, σ ≈ 0.9). At full size
    /// (16,000 transitions, the paper's network) a history of 8 gives the latent model a
    /// holdout NLL of −6.49 nats per transition against −3.82 with 2 steps and −5.13 for the
    /// history baseline, and the online posteriors still settle apart (+1.6…+2.5 for 18 cm,
    /// −2.0…−2.2 for 30 cm, σ < 0.1); docs/RESULTS.md has the flights. Set `history_steps` to
    /// choose.
    pub fn paper(variant: Variant) -> Self {
        Self {
            variant,
            history_steps: match variant {
                Variant::Mbrl => 0,
                Variant::History => 8,
                Variant::Known | Variant::Latent => DYNAMICS_VARIABLE_HISTORY,
            },
            latent_dim: 1,
            members: 5,
            hidden_width: 200,
            hidden_layers: 4,
            learn_logvar_bounds: false,
            max_logvar_init: 0.5,
            min_logvar_init: -10.0,
        }
    }

    pub fn layout(&self) -> InputLayout {
        InputLayout {
            history_steps: self.history_steps,
            known_z: self.variant == Variant::Known,
            latent_dim: if self.variant == Variant::Latent {
                self.latent_dim
            } else {
                0
            },
        }
    }

    pub fn check(&self) -> Result<(), String> {
        if self.members == 0 || self.hidden_width == 0 || self.hidden_layers == 0 {
            return Err("members, hidden width and hidden layers must be at least 1".into());
        }
        // A checkpoint's manifest sizes the network built to load it: bounded, so a corrupt
        // or hostile file cannot ask for an unbounded allocation.
        if self.members > MAX_MEMBERS
            || self.hidden_width > MAX_HIDDEN_WIDTH
            || self.hidden_layers > MAX_HIDDEN_LAYERS
        {
            return Err(format!(
                "{} members of {}x{} exceed the limits ({MAX_MEMBERS} members, \
                 {MAX_HIDDEN_LAYERS} layers of {MAX_HIDDEN_WIDTH})",
                self.members, self.hidden_layers, self.hidden_width
            ));
        }
        if self.latent_dim > skyhook_msgs::MAX_LATENT_DIM {
            return Err(format!(
                "latent_dim {} exceeds the wire limit {}",
                self.latent_dim,
                skyhook_msgs::MAX_LATENT_DIM
            ));
        }
        if self.variant == Variant::Latent && self.latent_dim == 0 {
            return Err("the latent variant needs latent_dim >= 1".into());
        }
        if self.history_steps > skyhook_msgs::MAX_HISTORY_STEPS {
            return Err(format!(
                "history_steps {} exceeds the wire limit {}",
                self.history_steps,
                skyhook_msgs::MAX_HISTORY_STEPS
            ));
        }
        if self.min_logvar_init.partial_cmp(&self.max_logvar_init) != Some(std::cmp::Ordering::Less)
        {
            return Err("min_logvar_init must be below max_logvar_init".into());
        }
        Ok(())
    }
}

/// Largest ensemble a configuration may ask for.
pub const MAX_MEMBERS: usize = 64;
/// Widest hidden layer.
pub const MAX_HIDDEN_WIDTH: usize = 4096;
/// Deepest stack of hidden layers.
pub const MAX_HIDDEN_LAYERS: usize = 16;

/// Column layout of a model input row: `[s, a, (s, a) history most recent first, known z]`,
/// all standardised, then the latent z (unstandardised: its prior is already N(0, I)).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InputLayout {
    pub history_steps: usize,
    pub known_z: bool,
    pub latent_dim: usize,
}

impl InputLayout {
    /// Columns that are standardised (everything but the latent).
    pub fn observed_dim(&self) -> usize {
        (STATE_DIM + ACTION_DIM) * (1 + self.history_steps) + usize::from(self.known_z)
    }

    pub fn input_dim(&self) -> usize {
        self.observed_dim() + self.latent_dim
    }

    /// The observed part of one input row.
    ///
    /// `history` holds earlier steps, most recent first; where it is shorter than
    /// `history_steps` the row is padded with the oldest state known and zero action, as if the
    /// payload had hung still before the record began. The same padding is used in training
    /// and at run time.
    pub fn observed_row(
        &self,
        state: [f64; STATE_DIM],
        action: [f64; ACTION_DIM],
        history: &[([f64; STATE_DIM], [f64; ACTION_DIM])],
        known_z: Option<f64>,
        out: &mut Vec<f64>,
    ) {
        out.extend_from_slice(&state);
        out.extend_from_slice(&action);
        let oldest = history.last().map(|h| h.0).unwrap_or(state);
        for k in 0..self.history_steps {
            match history.get(k) {
                Some((s, a)) => {
                    out.extend_from_slice(s);
                    out.extend_from_slice(a);
                }
                None => {
                    out.extend_from_slice(&oldest);
                    out.extend_from_slice(&[0.0; ACTION_DIM]);
                }
            }
        }
        if self.known_z {
            out.push(known_z.unwrap_or(f64::NAN));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn input_dimensions_follow_the_variant() {
        let dims: Vec<usize> = Variant::ALL
            .iter()
            .map(|v| ModelConfig::paper(*v).layout().input_dim())
            .collect();
        // mbrl: s, a; history: + 8 pairs; known: + 8 pairs + cable; latent: + 8 pairs + z.
        assert_eq!(dims, vec![6, 6 + 8 * 6, 6 + 8 * 6 + 1, 6 + 8 * 6 + 1]);
    }

    #[test]
    fn short_histories_are_padded_with_the_oldest_state_and_no_action() {
        let layout = InputLayout {
            history_steps: 3,
            known_z: false,
            latent_dim: 0,
        };
        let mut row = Vec::new();
        layout.observed_row(
            [1.0, 1.0, 1.0],
            [0.5, 0.5, 0.5],
            &[([2.0, 2.0, 2.0], [0.1, 0.1, 0.1])],
            None,
            &mut row,
        );
        assert_eq!(row.len(), layout.observed_dim());
        assert_eq!(&row[6..12], &[2.0, 2.0, 2.0, 0.1, 0.1, 0.1]);
        assert_eq!(&row[12..18], &[2.0, 2.0, 2.0, 0.0, 0.0, 0.0]);
        assert_eq!(&row[18..24], &[2.0, 2.0, 2.0, 0.0, 0.0, 0.0]);
    }

    #[test]
    fn variants_parse_from_their_names() {
        for v in Variant::ALL {
            assert_eq!(v.name().parse::<Variant>().unwrap(), v);
        }
        assert!("pets".parse::<Variant>().unwrap_err().contains("unknown"));
    }
}
