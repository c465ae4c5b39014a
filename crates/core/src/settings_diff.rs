//! Where two JSON records of settings differ, key by key: what the demo store, the
//! result file and the checkpoint compare before reusing anything made with settings.

use serde_json::Value;

/// One setting that differs: its dotted key (`preset.epochs`; empty for a whole value),
/// the value recorded then (`Null` where absent) and the value now.
#[derive(Clone, Debug, PartialEq)]
pub struct Difference {
    pub key: String,
    pub had: Value,
    pub now: Value,
}

/// Every leaf setting where `had` and `now` differ, in key order. A key absent on one
/// side reads as `null`; numbers written as 1 and 1.0 are the same setting.
pub fn differences(had: &Value, now: &Value) -> Vec<Difference> {
    let mut out = Vec::new();
    walk("", had, now, &mut out);
    out
}

fn walk(prefix: &str, had: &Value, now: &Value, out: &mut Vec<Difference>) {
    match (had, now) {
        (Value::Object(a), Value::Object(b)) => {
            let keys: std::collections::BTreeSet<&String> = a.keys().chain(b.keys()).collect();
            for key in keys {
                let name = if prefix.is_empty() { key.clone() } else { format!("{prefix}.{key}") };
                walk(&name, a.get(key).unwrap_or(&Value::Null), b.get(key).unwrap_or(&Value::Null), out);
            }
        }
        (a, b) if a == b => {}
        (Value::Number(a), Value::Number(b)) if a.as_f64() == b.as_f64() => {}
        (a, b) => out.push(Difference { key: prefix.to_string(), had: a.clone(), now: b.clone() }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn nested_keys_are_named_and_equal_numbers_are_equal() {
        let had = json!({"preset": {"epochs": 10, "lr": 1.0, "render": {"width": 256}}, "seed": 100});
        let now = json!({"preset": {"epochs": 20, "lr": 1, "render": {"width": 256, "shadows": false}}, "seed": 100});
        let found = differences(&had, &now);
        assert_eq!(
            found,
            [
                Difference { key: "preset.epochs".into(), had: json!(10), now: json!(20) },
                Difference { key: "preset.render.shadows".into(), had: Value::Null, now: json!(false) },
            ]
        );
        assert!(differences(&had, &had).is_empty());
    }
}
