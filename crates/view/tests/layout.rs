//! The shipped Foxglove layout (`deploy/foxglove/skyhook-layout.json`) draws only what the view
//! publishes: every topic it names is one of the view's, and every plotted field exists in that
//! topic's JSON schema. Renaming a field of a view without the layout fails here.

use foxglove::Encode;
use serde_json::Value;
use skyhook_view::topics;
use skyhook_view::views::*;

fn layout() -> Value {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../deploy/foxglove/skyhook-layout.json");
    serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap()
}

fn schema_of(topic: &str) -> Option<Value> {
    let schema = match topic {
        topics::PAYLOAD => PayloadView::get_schema(),
        topics::PLAN => PlanView::get_schema(),
        topics::POSTERIOR => PosteriorView::get_schema(),
        topics::COMMAND => CommandView::get_schema(),
        topics::TELEMETRY => TelemetryView::get_schema(),
        topics::LATENCY => LatencyView::get_schema(),
        topics::TRUTH => TruthView::get_schema(),
        topics::BUS => BusView::get_schema(),
        _ => None,
    }?;
    Some(serde_json::from_slice(&schema.data).unwrap())
}

/// Splits `/cmd/vel.x_mps` into the view's topic and the field path after it.
fn split_path(path: &str) -> (&'static str, &str) {
    let topic = topics::ALL
        .iter()
        .filter(|t| path.starts_with(**t) && path[t.len()..].starts_with('.'))
        .max_by_key(|t| t.len())
        .unwrap_or_else(|| panic!("{path}: no topic of the view"));
    (topic, &path[topic.len() + 1..])
}

/// Walks `fields` (`dims[0].mean`) through a JSON schema.
fn has_field(schema: &Value, fields: &str) -> bool {
    let mut at = schema;
    for part in fields.split('.') {
        let (name, indexed) = match part.find('[') {
            Some(i) => (&part[..i], true),
            None => (part, false),
        };
        let Some(next) = at["properties"].get(name) else {
            return false;
        };
        at = if indexed { &next["items"] } else { next };
    }
    true
}

#[test]
fn the_layout_names_only_the_views_topics_and_fields() {
    let layout = layout();
    let panels = layout["configById"].as_object().unwrap();
    let mut named = Vec::new();
    let mut plotted = 0;
    for (id, config) in panels {
        for key in ["topicPath", "topicToRender"] {
            if let Some(t) = config[key].as_str() {
                named.push((id.clone(), t.to_owned()));
            }
        }
        if let Some(t) = config["imageMode"]["imageTopic"].as_str() {
            named.push((id.clone(), t.to_owned()));
        }
        for key in ["annotations", "topics"] {
            let map = if key == "annotations" {
                &config["imageMode"][key]
            } else {
                &config[key]
            };
            if let Some(map) = map.as_object() {
                named.extend(map.keys().map(|t| (id.clone(), t.clone())));
            }
        }
        for path in config["paths"].as_array().into_iter().flatten() {
            let value = path["value"].as_str().unwrap();
            let (topic, fields) = split_path(value);
            let schema = schema_of(topic).unwrap_or_else(|| panic!("{value}: not a JSON topic"));
            assert!(
                has_field(&schema, fields),
                "{id}: {value} is not in {topic}'s schema"
            );
            plotted += 1;
        }
    }
    for (id, topic) in &named {
        assert!(
            topics::ALL.contains(&topic.as_str()),
            "{id} names {topic}, not a view topic"
        );
    }
    assert!(
        named.len() >= 5 && plotted >= 10,
        "{named:?}, {plotted} plotted"
    );
    // Every panel in the config is placed in the layout tree, and every placed one configured.
    let mut placed = Vec::new();
    fn leaves(node: &Value, out: &mut Vec<String>) {
        match node {
            Value::String(s) => out.push(s.clone()),
            Value::Object(o) => {
                leaves(&o["first"], out);
                leaves(&o["second"], out);
            }
            _ => panic!("a layout node that is neither a panel nor a split: {node}"),
        }
    }
    leaves(&layout["layout"], &mut placed);
    placed.sort();
    let mut configured: Vec<_> = panels.keys().cloned().collect();
    configured.sort();
    assert_eq!(placed, configured);
}

#[test]
fn a_field_that_is_not_in_the_schema_is_found_missing() {
    let schema = schema_of(topics::POSTERIOR).unwrap();
    assert!(has_field(&schema, "dims[0].mean"));
    assert!(!has_field(&schema, "dims[0].median"));
    assert!(!has_field(&schema, "sigma"));
    assert_eq!(split_path("/cmd/vel.x_mps"), (topics::COMMAND, "x_mps"));
}
