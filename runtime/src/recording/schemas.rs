//! JSON Schemas (draft 2020-12) of the JSON channels of a recording, the MCAP `jsonschema`
//! schema encoding that Foxglove reads for `json` messages. They describe exactly what the
//! `serde` forms of the records in [`crate::record`] (and [`super::SegmentInfo`]) write; the
//! Python read-back test validates every message against them.

use serde_json::{json, Value};

fn num() -> Value {
    json!({"type": "number"})
}
fn int() -> Value {
    json!({"type": "integer", "minimum": 0})
}
fn string() -> Value {
    json!({"type": "string"})
}
fn boolean() -> Value {
    json!({"type": "boolean"})
}
fn any() -> Value {
    json!({})
}
fn nullable(v: Value) -> Value {
    json!({"anyOf": [v, {"type": "null"}]})
}
fn array(items: Value) -> Value {
    json!({"type": "array", "items": items})
}
fn one_of(values: &[&str]) -> Value {
    json!({"type": "string", "enum": values})
}
fn seconds() -> Value {
    json!({"type": "number", "minimum": 0, "description": "rig-clock seconds"})
}
fn authority() -> Value {
    one_of(&["policy", "operator"])
}
fn outcome() -> Value {
    one_of(&["success", "failure", "timeout", "aborted"])
}
fn object(title: &str, description: &str, props: Vec<(&str, Value)>) -> Value {
    let required: Vec<&str> = props.iter().map(|(k, _)| *k).collect();
    let properties: serde_json::Map<String, Value> =
        props.into_iter().map(|(k, v)| (k.to_string(), v)).collect();
    json!({
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "description": description,
        "type": "object",
        "properties": properties,
        "required": required,
        "additionalProperties": false,
    })
}
fn inner(v: Value) -> Value {
    let mut v = v;
    if let Some(o) = v.as_object_mut() {
        o.remove("$schema");
        o.remove("title");
    }
    v
}

fn identity() -> Value {
    nullable(inner(object(
        "Identity",
        "a file and its content hash",
        vec![("path", string()), ("hash", string())],
    )))
}

fn mode_thresholds() -> Value {
    inner(object(
        "ModeThresholds",
        "thresholds of one mode",
        vec![
            ("visual_support", num()),
            ("action_risk", num()),
            ("samples", int()),
        ],
    ))
}

/// `autointervene.EpisodeStart`.
pub fn episode_start() -> Value {
    object(
        "autointervene.EpisodeStart",
        "identities and settings of an episode (first message)",
        vec![
            ("episode", int()),
            ("time", seconds()),
            (
                "setup",
                inner(object(
                    "EpisodeSetup",
                    "what the environment said about the episode",
                    vec![
                        ("task", string()),
                        ("seed", nullable(int())),
                        ("detail", any()),
                    ],
                )),
            ),
            ("start", authority()),
            ("policy", identity()),
            ("memory", identity()),
            (
                "thresholds",
                nullable(inner(object(
                    "Thresholds",
                    "calibrated thresholds of both modes",
                    vec![
                        ("policy", mode_thresholds()),
                        ("operator", mode_thresholds()),
                    ],
                ))),
            ),
            ("config", string()),
            ("cameras", array(string())),
            ("action_hz", num()),
            ("rig_hz", num()),
            (
                "switching",
                nullable(one_of(&["monitor", "operator", "off"])),
            ),
        ],
    )
}

/// `autointervene.FrameSet`: the index of one step's camera images.
pub fn frame_set() -> Value {
    object(
        "autointervene.FrameSet",
        "the camera images of one policy step; image k of each camera channel belongs to message k of this channel",
        vec![
            ("step", int()),
            (
                "frames",
                array(inner(object(
                    "FrameInfo",
                    "one camera's frame",
                    vec![
                        ("camera", string()),
                        ("seq", int()),
                        ("time", seconds()),
                        ("width", int()),
                        ("height", int()),
                    ],
                ))),
            ),
        ],
    )
}

/// `autointervene.Step`.
pub fn step() -> Value {
    object(
        "autointervene.Step",
        "one 30 Hz policy step: the trajectory row",
        vec![
            ("step", int()),
            ("time", seconds()),
            ("authority", authority()),
            ("state", array(num())),
            ("action", array(num())),
            ("leader", array(num())),
            ("frame_seq", array(int())),
            ("proposal", nullable(int())),
        ],
    )
}

/// `autointervene.Command`.
pub fn command() -> Value {
    object(
        "autointervene.Command",
        "one rig cycle's command stream",
        vec![
            ("time", seconds()),
            ("authority", authority()),
            ("submitted", nullable(array(num()))),
            ("targets", array(num())),
        ],
    )
}

/// `autointervene.Proposal`.
pub fn proposal() -> Value {
    object(
        "autointervene.Proposal",
        "one proposal of the policy: [C*D] embeddings and an [H*A] chunk in robot units",
        vec![
            ("id", int()),
            ("step", int()),
            ("observed", seconds()),
            ("ready", seconds()),
            ("latency", seconds()),
            ("background", boolean()),
            ("views", int()),
            ("dim", int()),
            ("embeddings", array(num())),
            ("horizon", int()),
            ("action_dim", int()),
            ("actions", array(num())),
        ],
    )
}

/// `autointervene.Evaluation`.
pub fn evaluation() -> Value {
    object(
        "autointervene.Evaluation",
        "one evaluation of the monitor (the fields of replay's event, SPEC section 9) and what the loop did with it",
        vec![
            ("proposal", int()),
            ("frame", int()),
            ("time", seconds()),
            ("mode", authority()),
            ("visual_support", nullable(num())),
            ("action_risk", nullable(num())),
            ("action_risk_smoothed", nullable(num())),
            ("group", nullable(int())),
            (
                "references",
                array(json!({
                    "type": "array",
                    "prefixItems": [string(), int()],
                    "minItems": 2,
                    "maxItems": 2
                })),
            ),
            ("accepted", boolean()),
            ("reason", one_of(&["accepted", "rejected", "empty", "exhausted"])),
            ("counter", int()),
            ("authority", authority()),
            ("threshold_support", nullable(num())),
            ("threshold_risk", nullable(num())),
            ("switched", boolean()),
            ("applied", boolean()),
            ("late_steps", int()),
        ],
    )
}

/// `autointervene.Fault`.
pub fn fault() -> Value {
    object(
        "autointervene.Fault",
        "a fault and what it caused",
        vec![
            ("time", seconds()),
            ("step", int()),
            ("source", string()),
            ("kind", string()),
            ("message", string()),
        ],
    )
}

/// `autointervene.Operator`.
pub fn operator() -> Value {
    object(
        "autointervene.Operator",
        "an operator command as received",
        vec![
            ("time", seconds()),
            ("step", int()),
            (
                "command",
                json!({
                    "type": "object",
                    "properties": {
                        "command": one_of(&["take_over", "hand_back", "e_stop", "end"]),
                        "outcome": outcome()
                    },
                    "required": ["command"],
                    "additionalProperties": false
                }),
            ),
        ],
    )
}

/// `autointervene.Authority`.
pub fn authority_change() -> Value {
    object(
        "autointervene.Authority",
        "a change of authority",
        vec![
            ("time", seconds()),
            ("step", int()),
            ("to", authority()),
            ("cause", string()),
        ],
    )
}

/// `autointervene.WorldEvent`.
pub fn world() -> Value {
    object(
        "autointervene.WorldEvent",
        "a ground-truth event of the world (simulator)",
        vec![("time", seconds()), ("kind", string()), ("detail", any())],
    )
}

fn stats() -> Value {
    let keys = [
        "cycles",
        "steps",
        "proposals",
        "evaluations",
        "skipped_evaluations",
        "operator_steps",
        "cut_ins",
        "cut_outs",
        "faults",
        "dropped_records",
        "missed_cycles",
    ];
    inner(object(
        "EpisodeStats",
        "the loop's tally",
        keys.iter().map(|k| (*k, int())).collect(),
    ))
}

/// `autointervene.EpisodeEnd`.
pub fn episode_end() -> Value {
    object(
        "autointervene.EpisodeEnd",
        "the end of an episode (last message)",
        vec![
            ("episode", int()),
            ("time", seconds()),
            ("steps", int()),
            ("outcome", outcome()),
            ("judged_by", string()),
            ("stats", stats()),
        ],
    )
}

/// `autointervene.Segment`.
pub fn segment() -> Value {
    object(
        "autointervene.Segment",
        "an intervention segment: where it was cut from",
        vec![
            ("source", one_of(&["intervention"])),
            ("recording", string()),
            ("episode", int()),
            ("first_step", int()),
            ("end_step", int()),
            ("cut_in", string()),
            ("cut_out", string()),
        ],
    )
}
