//! `--set KEY=VALUE` overrides, as `train`, `eval` and `sweep` read them: a dotted key
//! reaches into tables, and the value is read as JSON, else as a string (`--set
//! epochs=20`, `--set render.shadows=false`, `--set model=vit-s16`).

use anyhow::{Context, Result};
use serde_json::{Map, Value};

/// One override: its dotted key and its value.
pub fn parse(item: &str) -> Result<(String, Value)> {
    let (key, raw) = item.split_once('=').with_context(|| {
        format!("--set `{item}`: expected KEY=VALUE, e.g. --set epochs=20 or --set render.shadows=false")
    })?;
    anyhow::ensure!(!key.is_empty(), "--set `{item}`: the key before `=` is empty");
    let value = serde_json::from_str(raw).unwrap_or_else(|_| Value::String(raw.to_string()));
    Ok((key.to_string(), value))
}

/// The override written back as `KEY=VALUE`, its value as compact JSON: what [`parse`]
/// reads back to the same key and value.
pub fn format(key: &str, value: &Value) -> String {
    format!("{key}={value}")
}

/// The overrides as one table of settings (`a.b=1` → `{"a": {"b": 1}}`); a later
/// override of the same key wins.
pub fn to_table(items: &[String]) -> Result<Map<String, Value>> {
    let mut table = Map::new();
    for item in items {
        let (key, value) = parse(item)?;
        let mut parts: Vec<&str> = key.split('.').collect();
        let leaf = parts.pop().unwrap_or_default();
        let mut node = &mut table;
        for part in parts {
            node = node
                .entry(part.to_string())
                .or_insert_with(|| Value::Object(Map::new()))
                .as_object_mut()
                .with_context(|| format!("--set `{item}`: `{part}` is set to a value and a table at once"))?;
        }
        node.insert(leaf.to_string(), value);
    }
    Ok(table)
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn values_read_as_json_else_as_strings_and_keys_nest() {
        let items: Vec<String> =
            ["epochs=20", "render.shadows=false", "render.width=224", "model=vit-s16"].map(String::from).into();
        let table = to_table(&items).unwrap();
        assert_eq!(
            Value::Object(table),
            json!({"epochs": 20, "render": {"shadows": false, "width": 224}, "model": "vit-s16"})
        );
        let (key, value) = parse("policy_lr=1e-4").unwrap();
        assert_eq!(parse(&format(&key, &value)).unwrap(), (key, value));
        assert!(parse("epochs").unwrap_err().to_string().contains("expected KEY=VALUE"));
        assert!(parse("=3").is_err());
        let clash = to_table(&["render=1".into(), "render.width=2".into()]).unwrap_err();
        assert!(clash.to_string().contains("a value and a table at once"), "{clash}");
    }
}
