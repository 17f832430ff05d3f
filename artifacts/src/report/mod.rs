//! The campaign report: the paper's Table I from the campaign's [`EvalRecord`]s and dataset
//! counts, as Markdown (`report/table1.md`), JSON (`report/table1.json`) and PNG plots
//! (`report/success.png`, `report/travel.png`), plus top-down strips of rollouts
//! ([`render_rollout_strip`]) and, when the campaign trained, the loss curve
//! (`report/loss.png`, [`plot_loss_png`]).
//!
//! Rows are the sizes of both splits (training first, each split's sizes sorted by short then
//! long side) followed by each split's "all" row; columns are the policies `baseline`,
//! `expert`, `learned` (then any other policy, by name). A cell reads
//! `success rate [lo, hi] / mean travel m` with the 95% Wilson interval, `—` where the policy
//! was not evaluated on that size (novel sizes have no expert; data-only campaigns have no
//! learned policy). An "all" row sums a policy's trials and successes over the split's sizes,
//! with its own Wilson interval, and averages travel and pushes over all its successful trials.
//!
//! In JSON an "all" row has `"size_cm": null`.
//!
//! Every table carries its [`Lineage`]: the sha256 of the campaign spec (of the canonical TOML
//! the report writes beside it as `report/spec.toml`), the dataset's identity
//! ([`crate::dataset_sha256`], the value checkpoints record) and, per column, the variant and
//! the artifacts (checkpoints, experts) its policy was built from, so that a Table I traces to
//! the exact bytes that made it.

mod draw;
mod loss;
mod plot;
mod strip;

pub use loss::{LossPoint, losses_of_checkpoint_meta, plot_loss_png};
pub use plot::{plot_success_png, plot_travel_png};
pub use strip::{MAX_STRIP_FRAMES, example_strips, render_rollout_strip};

use crate::error::{Error, Result};
use crate::eval::{EvalRecord, Split};
use crate::keys::{report_key, size_label};
use crate::manifest::DatasetCounts;
use crate::store::{ArtifactKind, ArtifactRef, ArtifactStore, sha256_hex};
use pushgen_core::Randomisation;
use pushgen_sim::evaluation::wilson_interval;
use pushgen_sim::geometry::{CuboidSize, Shape};
use serde::{Deserialize, Serialize};
use std::cmp::Ordering;

/// The policies of Table I's columns, in order.
pub const POLICIES: [&str; 3] = ["baseline", "expert", "learned"];

/// One cell of Table I (or of an "all" row).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Table1Row {
    /// The split.
    pub split: Split,
    /// Sides in cm, paper order (short, long); `None` for the split's "all" row.
    pub size_cm: Option<(f64, f64)>,
    /// Policy name.
    pub policy: String,
    /// Trials.
    pub trials: usize,
    /// Successful trials.
    pub successes: usize,
    /// successes / trials.
    pub success_rate: f64,
    /// 95% Wilson score interval of the success rate.
    pub success_ci95: (f64, f64),
    /// Mean fingertip travel over the successful trials, m.
    pub mean_travel_m: Option<f64>,
    /// Mean pushes over the successful trials.
    pub mean_pushes: Option<f64>,
}

/// Where a campaign's Table I came from, as its report job knows it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Provenance {
    /// The campaign spec as canonical TOML (`CampaignSpec::to_toml`).
    pub spec_toml: String,
    /// The dataset's identity ([`crate::dataset_sha256`] of the campaign's shards); `None`
    /// when it made no shards.
    pub dataset_sha256: Option<String>,
}

/// What one column of Table I was computed from.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ColumnLineage {
    /// The column's policy.
    pub policy: String,
    /// How the policy was made (the learned policy's training recipe), if there is more than
    /// one way.
    pub variant: Option<String>,
    /// Every artifact the column's evaluations name as their policy's source, sorted by key.
    pub built_from: Vec<ArtifactRef>,
}

/// The exact inputs of a Table I.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Lineage {
    /// sha256 of the spec's canonical TOML (`report/spec.toml`).
    pub spec_sha256: String,
    /// The dataset's identity, as checkpoints record it (`dataset.manifest_sha256`).
    pub dataset_sha256: Option<String>,
    /// One entry per policy column, in column order.
    pub columns: Vec<ColumnLineage>,
}

/// Table I with the dataset it came from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Table1 {
    /// The object every record pushed (written out only when it is not the paper's cuboid,
    /// so a cuboid campaign's `table1.json` is what it was before shapes).
    #[serde(default, skip_serializing_if = "Shape::is_cuboid")]
    pub shape: Shape,
    /// The ranges every trial's physics and sensor were drawn from, when the evaluations were
    /// randomised per trial (written out only then, so other tables keep their bytes).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub trial_randomisation: Option<Randomisation>,
    /// Every cell, sizes first then "all" rows, per split (training, novel).
    pub rows: Vec<Table1Row>,
    /// How much training data the campaign produced.
    pub dataset: DatasetCounts,
    /// What made it.
    pub lineage: Lineage,
}

fn cmp_size(a: (f64, f64), b: (f64, f64)) -> Ordering {
    a.0.total_cmp(&b.0).then(a.1.total_cmp(&b.1))
}

fn policy_rank(p: &str) -> (usize, &str) {
    (
        POLICIES
            .iter()
            .position(|q| *q == p)
            .unwrap_or(POLICIES.len()),
        p,
    )
}

/// A size in cm written as in keys (`6x14`), or as given if it is not a valid size.
pub fn size_text(size_cm: (f64, f64)) -> String {
    CuboidSize::from_cm(size_cm.0, size_cm.1)
        .map(size_label)
        .unwrap_or_else(|_| format!("{}x{}", size_cm.0, size_cm.1))
}

fn fail(reason: String) -> Error {
    Error::Report { reason }
}

impl Table1 {
    /// Builds the table from a campaign's evaluation records. Refuses two records of the same
    /// (split, size, policy), a size that appears in both splits, two variants in one
    /// column, records of two shapes and records whose trials ran in differently drawn worlds.
    pub fn build(
        records: &[EvalRecord],
        dataset: DatasetCounts,
        provenance: &Provenance,
    ) -> Result<Self> {
        let lineage = lineage(records, provenance)?;
        let shape = records.first().map_or(Shape::Cuboid, |r| r.summary.shape);
        if let Some(other) = records.iter().find(|r| r.summary.shape != shape) {
            return Err(fail(format!(
                "records of two shapes in one table: {shape} and {}",
                other.summary.shape
            )));
        }
        let trial_randomisation = records.first().and_then(|r| r.trial_randomisation);
        if let Some(other) = records
            .iter()
            .find(|r| r.trial_randomisation != trial_randomisation)
        {
            let described = |r: Option<Randomisation>| {
                r.map_or("the nominal world".to_string(), |r| r.describe())
            };
            return Err(fail(format!(
                "records of trials in two kinds of worlds in one table: {} and {} ({} on {})",
                described(trial_randomisation),
                described(other.trial_randomisation),
                other.summary.policy,
                size_text(other.summary.size_cm)
            )));
        }
        let mut cells: Vec<Table1Row> = records
            .iter()
            .map(|r| {
                let s = &r.summary;
                Table1Row {
                    split: r.split,
                    size_cm: Some(s.size_cm),
                    policy: s.policy.clone(),
                    trials: s.trials,
                    successes: s.successes,
                    success_rate: s.success_rate,
                    success_ci95: s.success_ci95,
                    mean_travel_m: s.mean_travel_m,
                    mean_pushes: s.mean_pushes,
                }
            })
            .collect();
        cells.sort_by(|a, b| {
            a.split
                .cmp(&b.split)
                .then(cmp_size(a.size_cm.unwrap(), b.size_cm.unwrap()))
                .then(policy_rank(&a.policy).cmp(&policy_rank(&b.policy)))
        });
        for w in cells.windows(2) {
            if w[0].split == w[1].split
                && w[0].size_cm == w[1].size_cm
                && w[0].policy == w[1].policy
            {
                return Err(fail(format!(
                    "two {} results for {} size {}",
                    w[0].policy,
                    w[0].split,
                    size_text(w[0].size_cm.unwrap())
                )));
            }
        }
        for t in cells.iter().filter(|c| c.split == Split::Training) {
            if cells
                .iter()
                .any(|n| n.split == Split::Novel && n.size_cm == t.size_cm)
            {
                return Err(fail(format!(
                    "size {} is in both the training and the novel split",
                    size_text(t.size_cm.unwrap())
                )));
            }
        }
        let mut rows = vec![];
        for split in [Split::Training, Split::Novel] {
            let of_split: Vec<&Table1Row> = cells.iter().filter(|c| c.split == split).collect();
            rows.extend(of_split.iter().map(|c| (*c).clone()));
            let mut policies: Vec<&str> = of_split.iter().map(|c| c.policy.as_str()).collect();
            policies.sort_by_key(|p| policy_rank(p));
            policies.dedup();
            for p in policies {
                let mine: Vec<&&Table1Row> = of_split.iter().filter(|c| c.policy == p).collect();
                rows.push(aggregate(split, p, &mine));
            }
        }
        Ok(Self {
            shape,
            trial_randomisation,
            rows,
            dataset,
            lineage,
        })
    }

    /// The policies with at least one row, in column order.
    pub fn policies(&self) -> Vec<String> {
        let mut p: Vec<&str> = POLICIES.to_vec();
        let mut extra: Vec<&str> = self
            .rows
            .iter()
            .map(|r| r.policy.as_str())
            .filter(|p| !POLICIES.contains(p))
            .collect();
        extra.sort_unstable();
        extra.dedup();
        p.extend(extra);
        p.into_iter().map(str::to_string).collect()
    }

    /// The sizes of `split`, sorted.
    pub fn sizes(&self, split: Split) -> Vec<(f64, f64)> {
        let mut s: Vec<(f64, f64)> = self
            .rows
            .iter()
            .filter(|r| r.split == split)
            .filter_map(|r| r.size_cm)
            .collect();
        s.sort_by(|a, b| cmp_size(*a, *b));
        s.dedup();
        s
    }

    /// The row of (split, size, policy); `size_cm: None` is the split's "all" row.
    pub fn cell(
        &self,
        split: Split,
        size_cm: Option<(f64, f64)>,
        policy: &str,
    ) -> Option<&Table1Row> {
        self.rows
            .iter()
            .find(|r| r.split == split && r.size_cm == size_cm && r.policy == policy)
    }

    /// The table as Markdown.
    pub fn to_markdown(&self) -> String {
        let policies = self.policies();
        let mut md = String::from("# Table I: closed-loop pushing\n\n");
        if !self.shape.is_cuboid() {
            md.push_str(&format!(
                "The pushed object is the {}, not the paper's cuboid (the campaign spec's `shape`).\n\n",
                self.shape
            ));
        }
        if let Some(r) = &self.trial_randomisation {
            md.push_str(&format!(
                "Every trial ran in a world of its own (the campaign spec's `[eval.randomise]`): {}, \
                 drawn for the trial's index, so trial i of every policy and size met the same conditions.\n\n",
                r.describe()
            ));
        }
        md.push_str(
            "Each cell: success rate [95% Wilson interval] / mean fingertip travel over the successful trials; \
             `—` where the policy was not evaluated on that size.\n\n",
        );
        md.push_str("| split | size (cm) |");
        for p in &policies {
            md.push_str(&format!(" {p} |"));
        }
        md.push_str("\n| --- | --- |");
        for _ in &policies {
            md.push_str(" --- |");
        }
        md.push('\n');
        for split in [Split::Training, Split::Novel] {
            let sizes = self.sizes(split);
            if sizes.is_empty() {
                continue;
            }
            let lines = sizes
                .iter()
                .map(|s| (size_text(*s), Some(*s)))
                .chain(std::iter::once(("**all**".to_string(), None)));
            for (label, size) in lines {
                let split_label = if size.is_some() {
                    split.to_string()
                } else {
                    format!("**{split}**")
                };
                md.push_str(&format!("| {split_label} | {label} |"));
                for p in &policies {
                    let cell = self.cell(split, size, p).map_or("—".to_string(), cell_text);
                    let cell = if size.is_none() && cell != "—" {
                        format!("**{cell}**")
                    } else {
                        cell
                    };
                    md.push_str(&format!(" {cell} |"));
                }
                md.push('\n');
            }
        }
        md.push_str(&format!(
            "\nDataset: {} image/action pairs in {} sequences, {} shards.\n",
            self.dataset.pairs, self.dataset.sequences, self.dataset.shards
        ));
        let trials: Vec<String> = policies
            .iter()
            .filter_map(|p| {
                let mut n: Vec<usize> = self
                    .rows
                    .iter()
                    .filter(|r| &r.policy == p && r.size_cm.is_some())
                    .map(|r| r.trials)
                    .collect();
                n.sort_unstable();
                n.dedup();
                match n.as_slice() {
                    [] => None,
                    [one] => Some(format!("{p} {one}")),
                    [lo, .., hi] => Some(format!("{p} {lo}-{hi}")),
                }
            })
            .collect();
        if !trials.is_empty() {
            md.push_str(&format!(
                "Trials per size: {}; an **all** row pools its split's trials.\n",
                trials.join(", ")
            ));
        }
        md.push_str(&self.lineage.to_markdown());
        md
    }

    /// The table as pretty JSON ending in a newline.
    pub fn to_json_bytes(&self) -> Vec<u8> {
        let mut out = serde_json::to_vec_pretty(self).expect("a table serialises");
        out.push(b'\n');
        out
    }

    /// Parses table JSON read from `key`.
    pub fn from_json(key: &str, bytes: &[u8]) -> Result<Self> {
        serde_json::from_slice(bytes).map_err(|e| Error::InvalidJson {
            key: key.to_string(),
            reason: e.to_string(),
        })
    }
}

impl Lineage {
    /// The "Lineage" section of `table1.md`: spec, dataset, and each column's variant and
    /// sources (checkpoints by key and sha256; many sources by count, as `table1.json` lists
    /// them all).
    pub fn to_markdown(&self) -> String {
        let mut md = String::from("\n## Lineage\n\n");
        md.push_str(&format!(
            "- spec: sha256 `{}` (`report/spec.toml`)\n",
            self.spec_sha256
        ));
        match &self.dataset_sha256 {
            Some(d) => md.push_str(&format!(
                "- dataset: sha256 `{d}` (of the shard listing; checkpoints record it as \
                 `dataset.manifest_sha256`)\n"
            )),
            None => md.push_str("- dataset: none (the campaign made no shards)\n"),
        }
        for c in &self.columns {
            let variant = c
                .variant
                .as_ref()
                .map_or(String::new(), |v| format!(", variant \"{v}\""));
            md.push_str(&format!("- {}{variant}", c.policy));
            match c.built_from.len() {
                0 => md.push_str(": built from no artifact\n"),
                1..=2 => {
                    md.push_str(", built from:\n");
                    for a in &c.built_from {
                        md.push_str(&format!("  - `{}` sha256 `{}`\n", a.key, a.sha256));
                    }
                }
                n => md.push_str(&format!(
                    ": built from {n} artifacts (listed in `table1.json`)\n"
                )),
            }
        }
        md
    }
}

/// The lineage of the table of `records`: one column per policy, its variant (one at most)
/// and the union of its records' sources.
fn lineage(records: &[EvalRecord], provenance: &Provenance) -> Result<Lineage> {
    let mut policies: Vec<&str> = records.iter().map(|r| r.summary.policy.as_str()).collect();
    policies.sort_by_key(|p| policy_rank(p));
    policies.dedup();
    let mut columns = Vec::new();
    for policy in policies {
        let mine: Vec<&EvalRecord> = records
            .iter()
            .filter(|r| r.summary.policy == policy)
            .collect();
        let mut variants: Vec<&Option<String>> = mine.iter().map(|r| &r.variant).collect();
        variants.sort();
        variants.dedup();
        let [variant] = variants[..] else {
            return Err(fail(format!(
                "the {policy} column mixes variants {variants:?}: one campaign evaluates one \
                 variant per policy"
            )));
        };
        let mut built_from: Vec<ArtifactRef> = mine
            .iter()
            .flat_map(|r| r.policy_artifacts.iter().cloned())
            .collect();
        built_from.sort_by(|a, b| a.key.cmp(&b.key));
        built_from.dedup();
        columns.push(ColumnLineage {
            policy: policy.to_string(),
            variant: variant.clone(),
            built_from,
        });
    }
    Ok(Lineage {
        spec_sha256: sha256_hex(provenance.spec_toml.as_bytes()),
        dataset_sha256: provenance.dataset_sha256.clone(),
        columns,
    })
}

/// `0.96 [0.87, 0.99] / 0.18 m`, or `... / —` without any successful trial.
fn cell_text(r: &Table1Row) -> String {
    let travel = r
        .mean_travel_m
        .map_or("—".to_string(), |t| format!("{t:.2} m"));
    format!(
        "{:.2} [{:.2}, {:.2}] / {travel}",
        r.success_rate, r.success_ci95.0, r.success_ci95.1
    )
}

fn aggregate(split: Split, policy: &str, rows: &[&&Table1Row]) -> Table1Row {
    let trials: usize = rows.iter().map(|r| r.trials).sum();
    let successes: usize = rows.iter().map(|r| r.successes).sum();
    let weighted = |f: fn(&Table1Row) -> Option<f64>| {
        let (sum, n) = rows
            .iter()
            .filter_map(|r| f(r).map(|v| (v * r.successes as f64, r.successes)))
            .fold((0.0, 0usize), |(s, k), (v, m)| (s + v, k + m));
        (n > 0).then(|| sum / n as f64)
    };
    Table1Row {
        split,
        size_cm: None,
        policy: policy.to_string(),
        trials,
        successes,
        success_rate: if trials > 0 {
            successes as f64 / trials as f64
        } else {
            0.0
        },
        success_ci95: wilson_interval(successes, trials),
        mean_travel_m: weighted(|r| r.mean_travel_m),
        mean_pushes: weighted(|r| r.mean_pushes),
    }
}

/// Everything the report job writes, in memory.
#[derive(Debug, Clone)]
pub struct RenderedReport {
    /// The table.
    pub table: Table1,
    /// `(file name, bytes)` of every report file, e.g. `("table1.md", ...)`.
    pub files: Vec<(String, Vec<u8>)>,
}

impl RenderedReport {
    /// Renders the spec the table names (`spec.toml`), the table (Markdown, JSON) and both
    /// plots; `strips` adds
    /// `rollout-{name}.png` files, e.g. strips of the learned policy; `losses` (the final
    /// checkpoint's curve and the batch size) adds `loss.png`.
    pub fn render(
        table: Table1,
        provenance: &Provenance,
        strips: Vec<(String, Vec<u8>)>,
        losses: Option<(&[LossPoint], u64)>,
    ) -> Result<Self> {
        if sha256_hex(provenance.spec_toml.as_bytes()) != table.lineage.spec_sha256 {
            return Err(fail(
                "the spec to write is not the spec the table's lineage names".into(),
            ));
        }
        let mut files = vec![
            (
                "spec.toml".to_string(),
                provenance.spec_toml.clone().into_bytes(),
            ),
            ("table1.md".to_string(), table.to_markdown().into_bytes()),
            ("table1.json".to_string(), table.to_json_bytes()),
            ("success.png".to_string(), plot_success_png(&table)?),
            ("travel.png".to_string(), plot_travel_png(&table)?),
        ];
        if let Some((points, batch_size)) = losses {
            files.push(("loss.png".to_string(), plot_loss_png(points, batch_size)?));
        }
        for (name, png) in strips {
            files.push((format!("rollout-{name}.png"), png));
        }
        Ok(Self { table, files })
    }

    /// Writes every file under `campaigns/{id}/report/` (kind `report`; the JSON's `records`
    /// is its number of rows, the others' 0).
    pub async fn write(
        &self,
        store: &ArtifactStore,
        campaign_id: &str,
    ) -> Result<Vec<ArtifactRef>> {
        let mut out = vec![];
        for (name, bytes) in &self.files {
            let records = if name == "table1.json" {
                self.table.rows.len() as u64
            } else {
                0
            };
            out.push(
                store
                    .put(
                        &report_key(campaign_id, name),
                        bytes.clone(),
                        ArtifactKind::Report,
                        records,
                    )
                    .await?,
            );
        }
        Ok(out)
    }
}
