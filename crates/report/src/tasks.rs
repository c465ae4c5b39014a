//! The 12 tasks of the protocol (DESIGN §3), in the paper's column order.
//!
//! The report works from the fields of the result files alone; this list only
//! fixes the order of columns, the paper's column names and how many tasks a
//! domain has, so that a domain with a missing task is shown as incomplete.
//! Tasks or domains outside it are still reported, after the known ones.

use coinbench_core::Metric;

/// One of the protocol's tasks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct KnownTask {
    /// The task id used by every command, e.g. `metaworld-drawer-open`.
    pub id: &'static str,
    /// The domain id, e.g. `metaworld`.
    pub domain: &'static str,
    /// The column name in the paper's per-task table, e.g. `drawer open`.
    pub paper_name: &'static str,
    pub metric: Metric,
}

/// A benchmark domain, in the paper's column order.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct KnownDomain {
    pub id: &'static str,
    /// As the paper's tables write it.
    pub title: &'static str,
}

pub const DOMAINS: [KnownDomain; 3] = [
    KnownDomain { id: "adroit", title: "Adroit" },
    KnownDomain { id: "metaworld", title: "MetaWorld" },
    KnownDomain { id: "dmc", title: "DMC" },
];

const fn task(id: &'static str, domain: &'static str, paper_name: &'static str, metric: Metric) -> KnownTask {
    KnownTask { id, domain, paper_name, metric }
}

// DMC is scored by normalised return, the manipulation domains by success (DESIGN §3).
const SUCCESS: Metric = Metric::Success;
const RETURN: Metric = Metric::NormalizedReturn;

pub const TASKS: [KnownTask; 12] = [
    task("adroit-pen", "adroit", "pen", SUCCESS),
    task("adroit-relocate", "adroit", "relocate", SUCCESS),
    task("metaworld-hammer", "metaworld", "hammer", SUCCESS),
    task("metaworld-drawer-open", "metaworld", "drawer open", SUCCESS),
    task("metaworld-button-press-topdown", "metaworld", "button press", SUCCESS),
    task("metaworld-bin-picking", "metaworld", "bin picking", SUCCESS),
    task("metaworld-assembly", "metaworld", "assembly", SUCCESS),
    task("dmc-walker-stand", "dmc", "walker stand", RETURN),
    task("dmc-walker-walk", "dmc", "walker walk", RETURN),
    task("dmc-reacher-easy", "dmc", "reacher easy", RETURN),
    task("dmc-finger-spin", "dmc", "finger spin", RETURN),
    task("dmc-cheetah-run", "dmc", "cheetah run", RETURN),
];

pub fn known_task(id: &str) -> Option<&'static KnownTask> {
    TASKS.iter().find(|t| t.id == id)
}

pub fn known_domain(id: &str) -> Option<&'static KnownDomain> {
    DOMAINS.iter().find(|d| d.id == id)
}

/// The protocol's tasks of a domain, in column order (empty for an unknown domain).
pub fn known_tasks_of(domain: &str) -> impl Iterator<Item = &'static KnownTask> + '_ {
    TASKS.iter().filter(move |t| t.domain == domain)
}
