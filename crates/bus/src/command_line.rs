//! A node's options as a command line, built from the node's own clap struct.
//!
//! Whoever starts a node (the experiments, the tests, a deployment's launcher) fills in the
//! node's options struct and asks for its command line ([`NodeArgs::to_args`]): a renamed
//! option is then a compile error at every caller, not a flag the node refuses at run time.
//! The struct's fields go through serde to clap's own description of the arguments
//! ([`clap::Args::augment_args`]), so a field's flag is whatever clap parses for it.
//!
//! A field serialises to a flag as clap reads it back: `None` and `false` to nothing, `true`
//! to `--flag`, a list to one `--flag=item` per item, anything else to `--flag=value` (the
//! `=` keeps a negative number from reading as a flag). A field at the node's default is left
//! out, so that options which conflict with one another (`--path` and `--mission`) can both
//! have defaults; the node's own default then applies (or, for an option clap also reads
//! from the environment, the node's environment). A value clap lists possible values
//! for must be one of them, so a value enum whose serde name is not its clap name is refused
//! by name instead of written. Non-finite floats serialise as nothing (serde_json has no
//! number for them); no node option takes one.

use serde::Serialize;

/// Why a struct could not be written as a command line: a mismatch between its serde form
/// and its clap arguments, which the round-trip test of every node's options catches.
#[derive(Debug, thiserror::Error)]
pub enum CommandLineError {
    #[error("the options do not serialise to a map of fields: {0}")]
    NotAMap(String),
    #[error(
        "field `{0}` is not one of the command's arguments (a serde rename, or a skipped field?)"
    )]
    UnknownField(String),
    #[error("argument `{0}` has no long flag to write it with")]
    NoLongFlag(String),
    #[error("field `{field}`: `{value}` is not one of its possible values ({possible})")]
    NotAPossibleValue {
        field: String,
        value: String,
        possible: String,
    },
    #[error("field `{field}`: a nested value ({value}) has no command-line form; flatten it in serde as in clap")]
    Nested { field: String, value: String },
}

/// A node's own options: the clap struct its binary flattens beside [`crate::node::BusArgs`]
/// (which the launcher sets through the environment), with the program that takes them.
pub trait NodeArgs: clap::Args + clap::FromArgMatches + Serialize {
    /// The node's executable, as the workspace builds it.
    const PROGRAM: &'static str;

    /// These options as the node's command line (without the program name).
    ///
    /// # Panics
    /// When the struct's serde form does not match its clap arguments: a programming error
    /// in the node crate, which its round-trip test shows.
    fn to_args(&self) -> Vec<String>
    where
        Self: Sized,
    {
        let defaults = Self::from_args(std::iter::empty::<String>()).ok();
        to_args_beside(self, defaults.as_ref())
            .unwrap_or_else(|e| panic!("{}'s options: {e}", Self::PROGRAM))
    }

    /// The options the node runs with given `args` (no program name), read as the node would
    /// read them but without the environment: what a caller builds is what the node gets.
    fn from_args<I, S>(args: I) -> Result<Self, clap::Error>
    where
        I: IntoIterator<Item = S>,
        S: Into<std::ffi::OsString> + Clone,
        Self: Sized,
    {
        let command = without_environment(Self::augment_args(
            clap::Command::new(Self::PROGRAM).no_binary_name(true),
        ));
        let matches = command.try_get_matches_from(args)?;
        Self::from_arg_matches(&matches)
    }

    /// The options the node runs with when given none (its defaults; the environment is not
    /// read).
    ///
    /// # Panics
    /// When the node has a required option: such a struct has no defaults.
    fn defaults() -> Self
    where
        Self: Sized,
    {
        Self::from_args(std::iter::empty::<String>())
            .unwrap_or_else(|e| panic!("{} has no defaults: {e}", Self::PROGRAM))
    }
}

/// Checks that every case's command line reads back as that case, and that together the
/// cases set every one of `T`'s options away from its default: a node's round-trip test,
/// which fails when a field's flag, name or value form stops matching clap's, or when a new
/// option is not covered. Returns what was wrong, by field.
pub fn check_round_trip<T>(cases: &[T]) -> Result<(), String>
where
    T: NodeArgs + PartialEq + std::fmt::Debug,
{
    let defaults = T::from_args(std::iter::empty::<String>()).ok();
    let mut written = std::collections::BTreeSet::new();
    for case in cases {
        let line = to_args_beside(case, defaults.as_ref()).map_err(|e| e.to_string())?;
        let read = T::from_args(&line).map_err(|e| format!("{line:?} does not parse: {e}"))?;
        if &read != case {
            return Err(format!("{line:?} reads back as\n{read:?}\nnot\n{case:?}"));
        }
        written.extend(
            line.iter()
                .filter_map(|a| a.strip_prefix("--"))
                .map(|a| a.split('=').next().unwrap_or(a).to_owned()),
        );
    }
    let command = T::augment_args(clap::Command::new(T::PROGRAM));
    let missed: Vec<String> = command
        .get_arguments()
        .filter_map(|a| a.get_long())
        .filter(|long| !written.contains(*long))
        .map(str::to_owned)
        .collect();
    if missed.is_empty() {
        Ok(())
    } else {
        Err(format!(
            "no case sets these options away from their defaults: --{}",
            missed.join(", --")
        ))
    }
}

/// Implements [`NodeArgs`] for a node's options struct, with `program` its executable, and
/// `Default` as the options the node runs with when given none.
#[macro_export]
macro_rules! node_args {
    ($options:ty, $program:literal) => {
        impl $crate::command_line::NodeArgs for $options {
            const PROGRAM: &'static str = $program;
        }

        /// What the node runs with when given no options ([`NodeArgs::defaults`]).
        ///
        /// [`NodeArgs::defaults`]: $crate::command_line::NodeArgs::defaults
        impl Default for $options {
            fn default() -> Self {
                <Self as $crate::command_line::NodeArgs>::defaults()
            }
        }
    };
}

/// `command` with no argument reading its value from the environment.
fn without_environment(command: clap::Command) -> clap::Command {
    command.mut_args(|arg| arg.env(None::<&str>))
}

/// `options` as a command line of `T`'s clap arguments (no program name), every field written.
pub fn to_args<T: clap::Args + Serialize>(options: &T) -> Result<Vec<String>, CommandLineError> {
    to_args_beside(options, None)
}

/// `options` as a command line, leaving out the fields equal to `defaults`' (when given).
fn to_args_beside<T: clap::Args + Serialize>(
    options: &T,
    defaults: Option<&T>,
) -> Result<Vec<String>, CommandLineError> {
    let command = T::augment_args(clap::Command::new("node"));
    let fields = fields_of(options)?;
    let default_fields = defaults.map(fields_of).transpose()?.unwrap_or_default();
    let mut line = Vec::new();
    for (field, value) in &fields {
        if default_fields.get(field) == Some(value) {
            continue;
        }
        let arg = command
            .get_arguments()
            .find(|a| a.get_id() == field.as_str())
            .ok_or_else(|| CommandLineError::UnknownField(field.clone()))?;
        let flag = arg
            .get_long()
            .ok_or_else(|| CommandLineError::NoLongFlag(field.clone()))?;
        match value {
            serde_json::Value::Null => {}
            serde_json::Value::Bool(on) => match arg.get_action() {
                clap::ArgAction::SetTrue if *on => line.push(format!("--{flag}")),
                clap::ArgAction::SetFalse if !*on => line.push(format!("--{flag}")),
                clap::ArgAction::SetTrue | clap::ArgAction::SetFalse => {}
                _ => line.push(format!("--{flag}={on}")),
            },
            serde_json::Value::Array(items) => {
                for item in items {
                    line.push(format!("--{flag}={}", scalar(arg, field, item)?));
                }
            }
            other => line.push(format!("--{flag}={}", scalar(arg, field, other)?)),
        }
    }
    Ok(line)
}

/// `options`' fields, by serde.
fn fields_of<T: Serialize>(
    options: &T,
) -> Result<serde_json::Map<String, serde_json::Value>, CommandLineError> {
    match serde_json::to_value(options).map_err(|e| CommandLineError::NotAMap(e.to_string()))? {
        serde_json::Value::Object(fields) => Ok(fields),
        other => Err(CommandLineError::NotAMap(other.to_string())),
    }
}

/// A scalar's text for `arg`, checked against its possible values when clap lists some.
fn scalar(
    arg: &clap::Arg,
    field: &str,
    value: &serde_json::Value,
) -> Result<String, CommandLineError> {
    let text = match value {
        serde_json::Value::String(s) => s.clone(),
        serde_json::Value::Number(n) => n.to_string(),
        serde_json::Value::Bool(b) => b.to_string(),
        other => {
            return Err(CommandLineError::Nested {
                field: field.to_owned(),
                value: other.to_string(),
            })
        }
    };
    let possible = arg.get_possible_values();
    if !possible.is_empty() && !possible.iter().any(|p| p.matches(&text, false)) {
        return Err(CommandLineError::NotAPossibleValue {
            field: field.to_owned(),
            value: text,
            possible: possible
                .iter()
                .map(|p| p.get_name().to_owned())
                .collect::<Vec<_>>()
                .join(", "),
        });
    }
    Ok(text)
}

/// Serialises a value by its `Display` text: for option types parsed with `FromStr`, whose
/// `Display` is its inverse (`#[serde(serialize_with = "...::as_text")]`, or a `Serialize`
/// impl calling it).
pub fn as_text<T: std::fmt::Display, S: serde::Serializer>(
    value: &T,
    serializer: S,
) -> Result<S::Ok, S::Error> {
    serializer.collect_str(value)
}

#[cfg(test)]
mod tests {
    use std::path::PathBuf;

    use super::*;

    #[derive(clap::ValueEnum, Serialize, Clone, Copy, Debug, PartialEq)]
    #[serde(rename_all = "kebab-case")]
    enum Shape {
        Circle,
        FigureEight,
    }

    #[derive(clap::Args, Serialize, Debug, Clone, PartialEq)]
    struct Inner {
        #[arg(long, default_value_t = 1.5)]
        gain: f64,
    }

    #[derive(clap::Args, Serialize, Debug, Clone, PartialEq)]
    struct Options {
        #[arg(long, value_enum, default_value_t = Shape::Circle)]
        shape: Shape,
        #[arg(long)]
        model: Option<PathBuf>,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long)]
        once: bool,
        #[arg(long = "extra-arg", allow_hyphen_values = true)]
        extra: Vec<String>,
        #[arg(long, value_delimiter = ',', allow_hyphen_values = true, default_values_t = [0.0, 0.0])]
        offset_m: Vec<f64>,
        #[arg(long)]
        bias: Option<f64>,
        #[command(flatten)]
        #[serde(flatten)]
        inner: Inner,
    }

    impl NodeArgs for Options {
        const PROGRAM: &'static str = "test-node";
    }

    fn every_field_set() -> Options {
        Options {
            shape: Shape::FigureEight,
            model: Some(PathBuf::from("models/a b.skm")),
            seed: 42,
            once: true,
            extra: vec!["--window=8".into(), "x".into()],
            offset_m: vec![-1.25, 3.0],
            bias: Some(-0.5),
            inner: Inner { gain: 2.75 },
        }
    }

    #[test]
    fn a_command_line_reads_back_as_the_options_it_was_written_from() {
        let options = every_field_set();
        let line = options.to_args();
        assert_eq!(Options::from_args(&line).unwrap(), options, "{line:?}");
        let defaults = Options::defaults();
        assert_eq!(Options::from_args(defaults.to_args()).unwrap(), defaults);
        assert!(defaults.to_args().is_empty(), "{:?}", defaults.to_args());
        let mut one_changed = Options::defaults();
        one_changed.seed = 3;
        assert_eq!(one_changed.to_args(), ["--seed=3"]);
        assert!(
            !to_args(&defaults)
                .unwrap()
                .iter()
                .any(|a| a.starts_with("--once")),
            "false writes nothing"
        );
    }

    #[test]
    fn the_round_trip_check_names_an_option_no_case_covers() {
        assert_eq!(check_round_trip(&[every_field_set()]), Ok(()));
        let mut partial = every_field_set();
        partial.seed = 0;
        let error = check_round_trip(&[partial]).unwrap_err();
        assert!(error.ends_with("--seed"), "{error}");
    }

    #[test]
    fn a_value_clap_does_not_accept_is_refused_by_name() {
        // serde's name of a variant is not clap's unless the enum says so.
        #[derive(clap::ValueEnum, Serialize, Clone, Copy, Debug)]
        enum Unrenamed {
            FigureEight,
        }
        #[derive(clap::Args, Serialize)]
        struct Misnamed {
            #[arg(long, value_enum)]
            shape: Option<Unrenamed>,
        }
        let error = to_args(&Misnamed {
            shape: Some(Unrenamed::FigureEight),
        })
        .unwrap_err();
        assert!(
            matches!(&error, CommandLineError::NotAPossibleValue { field, value, .. }
                if field == "shape" && value == "FigureEight"),
            "{error}"
        );
    }

    #[test]
    fn a_field_clap_does_not_know_is_refused_by_name() {
        #[derive(clap::Args, Serialize)]
        struct Renamed {
            #[arg(long)]
            #[serde(rename = "seed_value")]
            seed: u64,
        }
        let error = to_args(&Renamed { seed: 1 }).unwrap_err();
        assert!(
            matches!(&error, CommandLineError::UnknownField(f) if f == "seed_value"),
            "{error}"
        );
    }

    #[test]
    fn the_environment_does_not_reach_a_callers_options() {
        #[derive(clap::Args, Serialize, Debug)]
        struct WithEnv {
            #[arg(long, env = "SKYHOOK_DRONE", default_value_t = 1)]
            seed: u64,
        }
        let command = <WithEnv as clap::Args>::augment_args(clap::Command::new("node"));
        assert!(command.get_arguments().any(|a| a.get_env().is_some()));
        let command = without_environment(command);
        assert!(command.get_arguments().all(|a| a.get_env().is_none()));
    }
}
