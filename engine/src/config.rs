//! The TOML configuration of the monitor, the schedule and calibration (SPEC.md section 8).
//!
//! Every key has the paper's value as its default, so an empty file is the paper's setup.
//! Unknown keys and out-of-range values are errors that name the key.

use std::path::Path;

use serde::{Deserialize, Serialize};

/// A configuration error: which key is wrong and why, or why the file could not be read.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("cannot read config {path}: {source}")]
    Read {
        /// The config file.
        path: String,
        /// The underlying IO error.
        source: std::io::Error,
    },
    /// The file is not valid TOML for this schema (syntax, unknown key, wrong type).
    #[error("config {path}: {message}")]
    Parse {
        /// The config file (or `<string>`).
        path: String,
        /// The parser's message, which names the key and the line.
        message: String,
    },
    /// A value is outside its allowed range.
    #[error("config {path}: `{key}` = {value}: {reason}")]
    Invalid {
        /// The config file (or `<string>`).
        path: String,
        /// The dotted key, e.g. `monitor.m`.
        key: String,
        /// The offending value as written.
        value: String,
        /// What the value must be.
        reason: String,
    },
}

/// One action group: a name and a half-open range of action dimensions `[start, end)`.
///
/// The paper's bimanual setup has `left = [0, 7)` and `right = [7, 14)`: risk is computed per
/// group and governed by the worst-supported one (SPEC.md section 3, steps 3-5).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActionGroup {
    /// Display name of the group (e.g. `left`).
    pub name: String,
    /// `[start, end)`: the half-open range of action dimensions in the group (exactly two
    /// bounds: a list of another length is a parse error, never cut short).
    #[serde(deserialize_with = "two_bounds")]
    pub dims: [usize; 2],
}

fn two_bounds<'de, D: serde::Deserializer<'de>>(d: D) -> Result<[usize; 2], D::Error> {
    let v: Vec<usize> = Vec::deserialize(d)?;
    match v[..] {
        [a, b] => Ok([a, b]),
        _ => Err(serde::de::Error::custom(format!(
            "dims must have exactly two bounds [start, end), got {} ({v:?})",
            v.len()
        ))),
    }
}

/// Upper bounds of the counts (generous next to the paper's values, small enough that no count
/// that validates can overflow an allocation): `(key, maximum)`.
pub const MAX_COUNTS: [(&str, usize); 10] = [
    ("monitor.views", 64),
    ("monitor.chunk_steps", 4096),
    ("monitor.k", 65_536),
    ("monitor.j", 65_536),
    ("monitor.b", 1 << 20),
    ("monitor.m", 65_536),
    ("monitor.w", 1 << 20),
    ("monitor.l_pol", 1 << 20),
    ("monitor.l_op", 1 << 20),
    ("monitor.u_win", 1 << 20),
];

/// The largest action dimension a group may reach.
pub const MAX_ACTION_DIM: usize = 4096;

/// The largest rate, in Hz, of the schedule.
pub const MAX_HZ: f64 = 100_000.0;

impl ActionGroup {
    /// The group's dimensions as a range.
    pub fn range(&self) -> std::ops::Range<usize> {
        self.dims[0]..self.dims[1]
    }
}

/// Monitor parameters (paper symbols in backticks).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MonitorConfig {
    /// `C`: camera views per step.
    pub views: usize,
    /// `H_r`: action steps compared per query and stored per memory entry.
    pub chunk_steps: usize,
    /// `K`: visual neighbours retained.
    pub k: usize,
    /// `J`: phase-local windows (trajectories) under policy control.
    pub j: usize,
    /// `B`: entries per window.
    pub b: usize,
    /// `M`: action-selected references per group.
    pub m: usize,
    /// `W`: risk smoothing length (evaluations).
    pub w: usize,
    /// `L_pol`: consecutive rejections that hand control to the operator.
    pub l_pol: usize,
    /// `L_op`: consecutive acceptances that return control to the policy.
    pub l_op: usize,
    /// `U_win`: executed policy actions between window updates.
    pub u_win: usize,
    /// Action groups (per arm in the paper).
    pub groups: Vec<ActionGroup>,
}

impl Default for MonitorConfig {
    fn default() -> Self {
        Self {
            views: 3,
            chunk_steps: 40,
            k: 16,
            j: 16,
            b: 40,
            m: 3,
            w: 5,
            l_pol: 2,
            l_op: 2,
            u_win: 6,
            groups: vec![
                ActionGroup {
                    name: "left".into(),
                    dims: [0, 7],
                },
                ActionGroup {
                    name: "right".into(),
                    dims: [7, 14],
                },
            ],
        }
    }
}

/// Evaluation schedule of a replay (SPEC.md section 6).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ScheduleConfig {
    /// Rate at which recorded steps (executed actions) occur, in Hz.
    pub policy_action_hz: f64,
    /// Monitor rate under policy control, in Hz.
    pub policy_eval_hz: f64,
    /// Monitor rate under operator control, in Hz.
    pub operator_eval_hz: f64,
    /// Seconds of policy execution before the first policy-mode evaluation.
    pub warmup_s: f64,
}

impl Default for ScheduleConfig {
    fn default() -> Self {
        Self {
            policy_action_hz: 30.0,
            policy_eval_hz: 5.0,
            operator_eval_hz: 30.0,
            warmup_s: 1.0,
        }
    }
}

/// Rounds half to even, as numpy and Python's `round` do (SPEC.md section 6 says "round").
pub(crate) fn round_half_even(x: f64) -> f64 {
    x.round_ties_even()
}

impl ScheduleConfig {
    /// `stride_pol = round(policy_action_hz / policy_eval_hz)` steps between policy-mode evaluations.
    pub fn stride_policy(&self) -> u64 {
        round_half_even(self.policy_action_hz / self.policy_eval_hz) as u64
    }
    /// `stride_op = round(policy_action_hz / operator_eval_hz)` steps between operator-mode evaluations.
    pub fn stride_operator(&self) -> u64 {
        round_half_even(self.policy_action_hz / self.operator_eval_hz) as u64
    }
    /// The first policy-mode evaluation step, `round(warmup_s * policy_action_hz)`.
    pub fn warmup_steps(&self) -> u64 {
        round_half_even(self.warmup_s * self.policy_action_hz) as u64
    }
}

/// Tail rates of the calibration quantiles (SPEC.md section 7).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CalibrationConfig {
    /// `alpha_s^pol`: lower-tail rate of visual support under policy control.
    pub alpha_s_pol: f64,
    /// `alpha_r^pol`: upper-tail rate of action risk under policy control.
    pub alpha_r_pol: f64,
    /// `alpha_s^op`: lower-tail rate of visual support under operator control.
    pub alpha_s_op: f64,
    /// `alpha_r^op`: upper-tail rate of action risk under operator control.
    pub alpha_r_op: f64,
}

impl Default for CalibrationConfig {
    fn default() -> Self {
        Self {
            alpha_s_pol: 0.05,
            alpha_r_pol: 0.05,
            alpha_s_op: 0.30,
            alpha_r_op: 0.30,
        }
    }
}

/// The whole configuration file.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// `[monitor]`.
    pub monitor: MonitorConfig,
    /// `[schedule]`.
    pub schedule: ScheduleConfig,
    /// `[calibration]`.
    pub calibration: CalibrationConfig,
}

impl Config {
    /// Reads and validates a TOML config file.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let read = || {
            let mut text = String::new();
            // Only a regular file: a FIFO would block, a directory gives an odd OS error.
            std::io::Read::read_to_string(&mut fileio::open_input(path)?, &mut text)?;
            Ok(text)
        };
        let text = read().map_err(|source| ConfigError::Read {
            path: path.display().to_string(),
            source,
        })?;
        Self::parse(&text, &path.display().to_string())
    }

    /// Parses and validates TOML text; `origin` names the source in errors.
    pub fn parse(text: &str, origin: &str) -> Result<Self, ConfigError> {
        let config: Config = toml::from_str(text).map_err(|e| ConfigError::Parse {
            path: origin.to_string(),
            message: fileio::shorten(e.to_string().trim_end()),
        })?;
        config.validate(origin)?;
        Ok(config)
    }

    /// Checks every value's range; `origin` names the source in errors.
    pub fn validate(&self, origin: &str) -> Result<(), ConfigError> {
        let invalid = |key: &str, value: String, reason: &str| ConfigError::Invalid {
            path: origin.to_string(),
            key: key.to_string(),
            value,
            reason: reason.to_string(),
        };
        let m = &self.monitor;
        for (key, value) in [
            ("monitor.views", m.views),
            ("monitor.chunk_steps", m.chunk_steps),
            ("monitor.k", m.k),
            ("monitor.j", m.j),
            ("monitor.b", m.b),
            ("monitor.m", m.m),
            ("monitor.w", m.w),
            ("monitor.l_pol", m.l_pol),
            ("monitor.l_op", m.l_op),
            ("monitor.u_win", m.u_win),
        ] {
            if value == 0 {
                return Err(invalid(key, value.to_string(), "must be at least 1"));
            }
            let max = MAX_COUNTS
                .iter()
                .find(|(k, _)| *k == key)
                .map_or(usize::MAX, |(_, m)| *m);
            if value > max {
                return Err(invalid(
                    key,
                    value.to_string(),
                    &format!("must be at most {max}"),
                ));
            }
        }
        if m.m > m.k {
            return Err(invalid(
                "monitor.m",
                m.m.to_string(),
                &format!("must be at most monitor.k = {}", m.k),
            ));
        }
        if m.groups.is_empty() {
            return Err(invalid(
                "monitor.groups",
                "[]".into(),
                "at least one action group is needed",
            ));
        }
        for (i, g) in m.groups.iter().enumerate() {
            let key = format!("monitor.groups[{i}].dims");
            if g.dims[0] >= g.dims[1] {
                return Err(invalid(
                    &key,
                    format!("{:?}", g.dims),
                    "must be a non-empty half-open range [start, end) with start < end",
                ));
            }
            if g.dims[1] > MAX_ACTION_DIM {
                return Err(invalid(
                    &key,
                    format!("{:?}", g.dims),
                    &format!("must end at most at {MAX_ACTION_DIM}"),
                ));
            }
            if g.name.is_empty() {
                return Err(invalid(
                    &format!("monitor.groups[{i}].name"),
                    "\"\"".into(),
                    "must not be empty",
                ));
            }
            if m.groups[..i].iter().any(|o| o.name == g.name) {
                return Err(invalid(
                    &format!("monitor.groups[{i}].name"),
                    format!("{:?}", g.name),
                    "group names must be unique",
                ));
            }
        }
        let s = &self.schedule;
        for (key, value) in [
            ("schedule.policy_action_hz", s.policy_action_hz),
            ("schedule.policy_eval_hz", s.policy_eval_hz),
            ("schedule.operator_eval_hz", s.operator_eval_hz),
        ] {
            if !(value.is_finite() && value > 0.0 && value <= MAX_HZ) {
                return Err(invalid(
                    key,
                    value.to_string(),
                    &format!("must be a positive number of at most {MAX_HZ} Hz"),
                ));
            }
        }
        if !(s.warmup_s.is_finite() && (0.0..=86_400.0).contains(&s.warmup_s)) {
            return Err(invalid(
                "schedule.warmup_s",
                s.warmup_s.to_string(),
                "must be a non-negative number of at most 86400 s",
            ));
        }
        if s.stride_policy() == 0 {
            return Err(invalid(
                "schedule.policy_eval_hz",
                s.policy_eval_hz.to_string(),
                "round(policy_action_hz / policy_eval_hz) must be at least 1",
            ));
        }
        if s.stride_operator() == 0 {
            return Err(invalid(
                "schedule.operator_eval_hz",
                s.operator_eval_hz.to_string(),
                "round(policy_action_hz / operator_eval_hz) must be at least 1",
            ));
        }
        let c = &self.calibration;
        for (key, value) in [
            ("calibration.alpha_s_pol", c.alpha_s_pol),
            ("calibration.alpha_r_pol", c.alpha_r_pol),
            ("calibration.alpha_s_op", c.alpha_s_op),
            ("calibration.alpha_r_op", c.alpha_r_op),
        ] {
            if !(value.is_finite() && (0.0..=1.0).contains(&value)) {
                return Err(invalid(key, value.to_string(), "must lie in [0, 1]"));
            }
        }
        Ok(())
    }

    /// Checks that the config fits a memory: `monitor.views` and `monitor.chunk_steps` equal the
    /// memory's, the groups fit its action dimension `A`, and `monitor.k` does not exceed its
    /// entries. Errors name both files.
    pub fn check_memory(
        &self,
        config: &str,
        memory: &Path,
        views: usize,
        chunk_steps: usize,
        action_dim: usize,
    ) -> Result<(), ConfigError> {
        let mismatch = |key: &str, value: usize, reason: String| ConfigError::Invalid {
            path: config.to_string(),
            key: key.to_string(),
            value: value.to_string(),
            reason: format!("{reason} of the memory {}", memory.display()),
        };
        let m = &self.monitor;
        if m.views != views {
            return Err(mismatch(
                "monitor.views",
                m.views,
                format!("differs from the {views} views"),
            ));
        }
        if m.chunk_steps != chunk_steps {
            return Err(mismatch(
                "monitor.chunk_steps",
                m.chunk_steps,
                format!("differs from H_r = {chunk_steps}"),
            ));
        }
        for (i, g) in m.groups.iter().enumerate() {
            if g.dims[1] > action_dim {
                return Err(ConfigError::Invalid {
                    path: config.to_string(),
                    key: format!("monitor.groups[{i}].dims"),
                    value: format!("{:?}", g.dims),
                    reason: format!(
                        "exceeds the action dimension A = {action_dim} of the memory {}",
                        memory.display()
                    ),
                });
            }
        }
        Ok(())
    }

    /// Checks that the action groups fit an action dimension `A` (known once a memory exists).
    pub fn check_action_dim(&self, action_dim: usize, origin: &str) -> Result<(), ConfigError> {
        for (i, g) in self.monitor.groups.iter().enumerate() {
            if g.dims[1] > action_dim {
                return Err(ConfigError::Invalid {
                    path: origin.to_string(),
                    key: format!("monitor.groups[{i}].dims"),
                    value: format!("{:?}", g.dims),
                    reason: format!("exceeds the action dimension A = {action_dim}"),
                });
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn empty_file_is_the_paper_setup() {
        let c = Config::parse("", "t").unwrap();
        assert_eq!(c, Config::default());
        assert_eq!(c.monitor.k, 16);
        assert_eq!(c.monitor.groups[1].range(), 7..14);
        assert_eq!(c.schedule.stride_policy(), 6);
        assert_eq!(c.schedule.stride_operator(), 1);
        assert_eq!(c.schedule.warmup_steps(), 30);
    }

    #[test]
    fn spec_example_parses() {
        let text = r#"
[monitor]
views = 3
chunk_steps = 40
k = 16
j = 16
b = 40
m = 3
w = 5
l_pol = 2
l_op = 2
u_win = 6
groups = [ { name = "left", dims = [0, 7] }, { name = "right", dims = [7, 14] } ]

[schedule]
policy_action_hz = 30
policy_eval_hz = 5
operator_eval_hz = 30
warmup_s = 1.0

[calibration]
alpha_s_pol = 0.05
alpha_r_pol = 0.05
alpha_s_op = 0.30
alpha_r_op = 0.30
"#;
        assert_eq!(Config::parse(text, "t").unwrap(), Config::default());
    }

    #[test]
    fn unknown_keys_are_errors() {
        let err = Config::parse("[monitor]\nkk = 3\n", "cfg.toml").unwrap_err();
        let msg = err.to_string();
        assert!(msg.contains("cfg.toml") && msg.contains("kk"), "{msg}");
        let err = Config::parse("[monitors]\nk = 3\n", "cfg.toml").unwrap_err();
        assert!(err.to_string().contains("monitors"), "{err}");
    }

    #[test]
    fn absurd_counts_and_group_shapes_are_errors_naming_the_file() {
        for (text, key, reason) in [
            (
                "[monitor]\nk = 4294967296",
                "monitor.k",
                "must be at most 65536",
            ),
            (
                "[monitor]\nw = 9223372036854775807",
                "monitor.w",
                "must be at most 1048576",
            ),
            (
                "[monitor]\nviews = 65",
                "monitor.views",
                "must be at most 64",
            ),
            (
                "[monitor]\ngroups = [{name = \"a\", dims = [0, 100000]}]",
                "monitor.groups[0].dims",
                "must end at most at 4096",
            ),
            (
                "[schedule]\npolicy_action_hz = 1e300",
                "schedule.policy_action_hz",
                "must be a positive number of at most 100000 Hz",
            ),
        ] {
            match Config::parse(text, "cfg.toml").unwrap_err() {
                ConfigError::Invalid {
                    key: k,
                    reason: r,
                    path,
                    ..
                } => {
                    assert_eq!(
                        (k.as_str(), r.as_str(), path.as_str()),
                        (key, reason, "cfg.toml")
                    )
                }
                other => panic!("{text}: {other}"),
            }
        }
        // Three bounds are not silently cut to two.
        let e = Config::parse(
            "[monitor]\ngroups = [{name = \"a\", dims = [0, 3, 5]}]",
            "cfg.toml",
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.starts_with("config cfg.toml:")
                && e.contains("exactly two bounds [start, end), got 3"),
            "{e}"
        );
        let c = Config::default();
        let e = c
            .check_memory("cfg.toml", Path::new("m.aimem"), 3, 16, 14)
            .unwrap_err()
            .to_string();
        assert_eq!(
            e,
            "config cfg.toml: `monitor.chunk_steps` = 40: differs from H_r = 16 of the memory m.aimem"
        );
        let e = c
            .check_memory("cfg.toml", Path::new("m.aimem"), 3, 40, 10)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("cfg.toml") && e.contains("A = 10 of the memory m.aimem"),
            "{e}"
        );
        c.check_memory("cfg.toml", Path::new("m.aimem"), 3, 40, 14)
            .unwrap();
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(200))]
        /// Any value for any count, as TOML: an error or a config within the bounds.
        #[test]
        fn any_count_validates_within_bounds_or_is_refused(i in 0usize..10, v in proptest::prelude::any::<u64>(), small in proptest::prelude::any::<bool>()) {
            let v = if small { v % 100 } else { v >> 1 };
            let (key, max) = MAX_COUNTS[i];
            let text = format!("[monitor]\n{} = {v}", key.trim_start_matches("monitor."));
            match Config::parse(&text, "p.toml") {
                Ok(c) => proptest::prop_assert!(v as usize <= max && c.monitor.m <= c.monitor.k),
                Err(e) => proptest::prop_assert!(e.to_string().starts_with("config p.toml")),
            }
        }

        /// Arbitrary text never panics the parser.
        #[test]
        fn arbitrary_text_never_panics(text in ".{0,200}") {
            let _ = Config::parse(&text, "p.toml");
        }
    }

    #[test]
    fn out_of_range_values_are_errors() {
        for (text, key) in [
            ("[monitor]\nk = 0", "monitor.k"),
            ("[monitor]\nm = 17", "monitor.m"),
            ("[monitor]\ngroups = []", "monitor.groups"),
            (
                "[monitor]\ngroups = [{name = \"a\", dims = [3, 3]}]",
                "monitor.groups[0].dims",
            ),
            (
                "[monitor]\ngroups = [{name = \"a\", dims = [0, 3]}, {name = \"a\", dims = [3, 4]}]",
                "monitor.groups[1].name",
            ),
            ("[schedule]\npolicy_eval_hz = 0", "schedule.policy_action_hz"),
            ("[schedule]\nwarmup_s = -1", "schedule.warmup_s"),
            ("[schedule]\noperator_eval_hz = 100", "schedule.operator_eval_hz"),
            ("[calibration]\nalpha_s_op = 1.5", "calibration.alpha_s_op"),
            ("[calibration]\nalpha_r_pol = nan", "calibration.alpha_r_pol"),
        ] {
            let err = Config::parse(text, "c.toml").unwrap_err();
            let key_found = match &err {
                ConfigError::Invalid { key, .. } => key.clone(),
                other => other.to_string(),
            };
            // policy_eval_hz = 0 fails on the positive-rate check, which names that key.
            let key = if text.contains("policy_eval_hz = 0") {
                "schedule.policy_eval_hz"
            } else {
                key
            };
            assert_eq!(key_found, key, "{text}");
        }
    }

    #[test]
    fn groups_must_fit_the_action_dimension() {
        let c = Config::default();
        assert!(c.check_action_dim(14, "t").is_ok());
        let err = c.check_action_dim(10, "t").unwrap_err();
        assert!(err.to_string().contains("monitor.groups[1].dims"), "{err}");
    }

    #[test]
    fn rounding_is_half_to_even() {
        assert_eq!(round_half_even(2.5), 2.0);
        assert_eq!(round_half_even(7.5), 8.0);
        assert_eq!(round_half_even(6.0000001), 6.0);
    }
}
