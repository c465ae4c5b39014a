//! The paper's numbers (`data/paper_results.json`, every number of its tables,
//! built into the binary), indexed by the row
//! labels of [`crate::schema::RowKey::label`].
//!
//! Per-task values come from the paper's per-task table. Domain and Mean values
//! come from the tables that print them (adapters, scaling, pyramid ablation,
//! compute); for the other rows they are aggregated from the per-task values with
//! the rule of `aggregate` (ARCHITECTURE.md, Protocol), which reproduces the paper's main table to 0.1.

use serde_json::Value;
use std::collections::BTreeMap;
use std::sync::OnceLock;

pub use crate::aggregate::MeanStd;
use crate::aggregate::{domain_score, overall_mean};
use crate::tasks::known_tasks_of;
use coinbench_core::Domain;

/// Everything the paper reports for one row.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PaperRow {
    /// Task id → value, from the per-task table.
    pub tasks: BTreeMap<String, MeanStd>,
    /// Domain id → value.
    pub domains: BTreeMap<String, MeanStd>,
    pub mean: Option<f64>,
}

#[derive(Debug, Clone, Default)]
pub struct Paper {
    rows: BTreeMap<String, PaperRow>,
}

const EMBEDDED: &str = include_str!("../data/paper_results.json");

/// The rows of the tables that print domain scores (adapters, feature-pyramid
/// ablation, scaling, compute), each entry under the label of its per-task row.
fn printed_domain_rows(root: &Value) -> Vec<(String, &Value)> {
    // Tables that print domain scores: (table, how its keys name a row).
    let by_family = |table: &str, name: fn(&str, &str) -> Option<String>| -> Vec<(String, &Value)> {
        let mut out = Vec::new();
        for (family, modules) in root.get(table).and_then(Value::as_object).into_iter().flatten() {
            for (module, entry) in modules.as_object().into_iter().flatten() {
                if let Some(label) = name(family, module) {
                    out.push((label, entry));
                }
            }
        }
        out
    };
    let mut printed: Vec<(String, &Value)> = Vec::new();
    printed.extend(by_family("adapters_full_finetune", |family, module| {
        Some(match module {
            "none" => format!("{family} Finetuned"),
            m => format!("{family} Finetuned + {m}"),
        })
    }));
    printed.extend(by_family("adapters_peft_frozen_backbone", |family, module| {
        Some(match module {
            "none" => format!("{family} Frozen"),
            m => format!("{family} PEFT + {m}"),
        })
    }));
    printed.extend(by_family("feature_pyramid_ablation_finetuned", |family, module| match module {
        "none" => Some(format!("{family} Finetuned")),
        "F2 only" => Some(format!("{family} Finetuned + CoIn (F2 only)")),
        "F1,F2,F3" => Some(format!("{family} Finetuned + CoIn")),
        _ => None,
    }));
    for (scale, entry) in root.get("scaling_vc1_finetuned").and_then(Value::as_object).into_iter().flatten() {
        let label = match scale.as_str() {
            "ViT-B" => "VC-1 Finetuned",
            "ViT-B + CoIn" => "VC-1 Finetuned + CoIn",
            "ViT-L" => "VC-1 ViT-L Finetuned",
            "ViT-L + CoIn" => "VC-1 ViT-L Finetuned + CoIn",
            _ => continue,
        };
        printed.push((label.to_string(), entry));
    }
    if let Some(entry) =
        root.get("compute_vitb16_224_batch1").and_then(|c| c.get("VC-1 + ViT-Adapter (injector and extractor)"))
    {
        printed.push(("VC-1 Finetuned + ViT-Adapter".to_string(), entry));
    }
    printed
}

impl Paper {
    /// The paper's numbers as shipped with the crate.
    pub fn embedded() -> &'static Paper {
        static PAPER: OnceLock<Paper> = OnceLock::new();
        PAPER.get_or_init(|| Paper::from_json(EMBEDDED).expect("the embedded paper_results.json parses"))
    }

    pub fn from_json(text: &str) -> anyhow::Result<Paper> {
        let root: Value = serde_json::from_str(text)?;
        let mut paper = Paper::default();

        let per_task = root
            .get("per_task")
            .and_then(Value::as_object)
            .ok_or_else(|| anyhow::anyhow!("paper results have no `per_task` table"))?;
        for (label, tasks) in per_task {
            let row = paper.rows.entry(label.clone()).or_default();
            for (task, value) in tasks.as_object().into_iter().flatten() {
                if let Some(v) = mean_std(value) {
                    row.tasks.insert(task.clone(), v);
                }
            }
        }

        let printed = printed_domain_rows(&root);

        // The first table that prints a row wins; the tests check that they agree.
        for (label, entry) in printed {
            let row = paper.rows.entry(label).or_default();
            for domain in Domain::ALL {
                if let Some(v) = entry.get(domain.name()).and_then(mean_std) {
                    row.domains.entry(domain.name().to_string()).or_insert(v);
                }
            }
            if row.mean.is_none() {
                row.mean = entry.get("mean").and_then(Value::as_f64);
            }
        }

        for row in paper.rows.values_mut() {
            row.fill_aggregates_from_tasks();
        }
        Ok(paper)
    }

    pub fn row(&self, label: &str) -> Option<&PaperRow> {
        self.rows.get(label)
    }

    /// All rows, by label.
    pub fn rows(&self) -> impl Iterator<Item = (&str, &PaperRow)> {
        self.rows.iter().map(|(k, v)| (k.as_str(), v))
    }
}

impl PaperRow {
    /// The main-table values aggregated from this row's per-task values (`aggregate`):
    /// per domain, the mean of the task means ± the mean of the task stds (the
    /// paper's "average standard deviation of each task"); Mean, the mean of the
    /// three domain scores. `None` where a task is missing.
    pub fn aggregated_from_tasks(&self) -> Option<(BTreeMap<String, MeanStd>, f64)> {
        let mut domains = BTreeMap::new();
        for domain in Domain::ALL {
            let cells: Option<Vec<MeanStd>> = known_tasks_of(domain).map(|t| self.tasks.get(&t.id).copied()).collect();
            domains.insert(domain.name().to_string(), domain_score(&cells?)?);
        }
        let means: Vec<f64> = Domain::ALL.iter().map(|d| domains[d.name()].mean).collect();
        let mean = overall_mean(&means)?;
        Some((domains, mean))
    }

    fn fill_aggregates_from_tasks(&mut self) {
        if let Some((domains, mean)) = self.aggregated_from_tasks() {
            for (domain, value) in domains {
                self.domains.entry(domain).or_insert(value);
            }
            self.mean.get_or_insert(mean);
        }
    }
}

fn mean_std(value: &Value) -> Option<MeanStd> {
    Some(MeanStd { mean: value.get("mean")?.as_f64()?, std: value.get("std").and_then(Value::as_f64) })
}

/// One row of the paper's ViT-Adapter comparison table (ViT-B/16 at 224×224,
/// MACs by ptflops, batch-1 latency on one RTX 3090).
#[derive(Debug, Clone, PartialEq)]
pub struct PaperCompute {
    /// The paper's row name, e.g. `VC-1 + CoIn (injector only)`.
    pub label: String,
    /// As printed: `88.9M`, `19.06G`.
    pub params: String,
    pub macs: String,
    pub latency_ms: f64,
    pub mean: f64,
}

/// The compute table's rows, by label.
pub fn compute_table() -> Vec<PaperCompute> {
    let root: Value = serde_json::from_str(EMBEDDED).expect("the embedded paper_results.json parses");
    let Some(table) = root.get("compute_vitb16_224_batch1").and_then(Value::as_object) else {
        return Vec::new();
    };
    table
        .iter()
        .filter_map(|(label, row)| {
            Some(PaperCompute {
                label: label.clone(),
                params: row.get("params")?.as_str()?.to_string(),
                macs: row.get("macs")?.as_str()?.to_string(),
                latency_ms: row.get("latency_ms")?.as_f64()?,
                mean: row.get("mean")?.as_f64()?,
            })
        })
        .collect()
}
