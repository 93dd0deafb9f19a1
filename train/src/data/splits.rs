//! Splits of the data by task and by scene variant, and the paper's two generalisation
//! experiments as presets.
//!
//! A [`SplitSpec`] selects robot episodes by instruction and by scene variant, and human (SSv2)
//! videos by task text and by template. Every criterion is optional (`None` = no restriction);
//! a record is selected when it passes all the criteria that apply to it:
//!
//! - `tasks`: robot episodes by `instruction`, human videos by their task text
//!   ([`Ssv2Video::text`]);
//! - `variants`: robot episodes by `variant` (exact); does not apply to human videos;
//! - `templates`: human videos by SSv2 template; does not apply to robot episodes.
//!
//! Task texts and templates compare after [`adapt2reward::instruction::normalize`] (lower case, runs of white space
//! collapsed), templates also with their slots' brackets dropped ([`normalize_template`]), so
//! `"Closing drawer"` matches `"closing drawer"` and `"Closing [Something]"` matches the SSv2
//! template `"Closing [something]"` and the labels-file key `"Closing something"`.
//!
//! Presets ([`environment_generalisation`], [`task_generalisation`]) follow section 4 and the
//! appendix of the paper: robot data from the scene variant `"train"`, test variants `"test1"`
//! (changed colours), `"test2"` (+ viewpoint), `"test3"` (+ object arrangement).
use serde::{Deserialize, Serialize};

use crate::data::episodes::EpisodeRecord;
use crate::data::ssv2::{generic_template, Ssv2Video};
use adapt2reward::error::{Error, Result};

/// The paper's four target tasks (environment generalisation trains and tests on them; task
/// generalisation tests on them).
pub const TARGET_TASKS: [&str; 4] = [
    "closing drawer",
    "moving cup away from the camera",
    "moving the handle of the faucet",
    "pushing cup from left to right",
];

/// Robot training tasks of the task-generalisation experiment.
pub const TASK_GENERALISATION_TRAIN_TASKS: [&str; 3] = [
    "opening drawer",
    "pushing cup from right to left",
    "poking cup so lightly that it doesn't or almost doesn't move",
];

/// Scene variant of the training environment.
pub const TRAIN_VARIANT: &str = "train";

/// Test scene variants: changed colours; + viewpoint; + object arrangement.
pub const TEST_VARIANTS: [&str; 3] = ["test1", "test2", "test3"];

/// The 12 SSv2 templates of the paper's human data (appendix); the first seven are the ones
/// that match the simulated tasks ("seven human tasks").
pub const PAPER_HUMAN_TEMPLATES: [&str; 12] = [
    "Closing [something]",
    "Moving [something] away from the camera",
    "Moving [something] towards the camera",
    "Opening [something]",
    "Pushing [something] from left to right",
    "Pushing [something] from right to left",
    "Poking [something] so lightly that it doesn't or almost doesn't move",
    "Moving [something] down",
    "Moving [something] up",
    "Pulling [something] from left to right",
    "Pulling [something] from right to left",
    "Pushing [something] with [something]",
];

use adapt2reward::instruction::normalize;

/// [`normalize`] of the template with its slots' brackets dropped
/// (`"Closing [Something]"` → `"closing something"`).
pub fn normalize_template(template: &str) -> String {
    normalize(&generic_template(template))
}

/// Which episodes / videos a split holds (see the module header). `Default` selects everything.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SplitSpec {
    #[serde(skip_serializing_if = "Option::is_none")]
    pub tasks: Option<Vec<String>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub variants: Option<Vec<String>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub templates: Option<Vec<String>>,
}

fn owned<S: AsRef<str>>(items: impl IntoIterator<Item = S>) -> Vec<String> {
    items.into_iter().map(|s| s.as_ref().to_string()).collect()
}

impl SplitSpec {
    /// Everything.
    pub fn all() -> Self {
        SplitSpec::default()
    }

    /// Restricts to these task texts.
    pub fn with_tasks<S: AsRef<str>>(mut self, tasks: impl IntoIterator<Item = S>) -> Self {
        self.tasks = Some(owned(tasks));
        self
    }

    /// Restricts robot episodes to these scene variants.
    pub fn with_variants<S: AsRef<str>>(mut self, variants: impl IntoIterator<Item = S>) -> Self {
        self.variants = Some(owned(variants));
        self
    }

    /// Restricts human videos to these SSv2 templates.
    pub fn with_templates<S: AsRef<str>>(mut self, templates: impl IntoIterator<Item = S>) -> Self {
        self.templates = Some(owned(templates));
        self
    }

    /// Whether a task text passes `tasks`.
    pub fn matches_task(&self, text: &str) -> bool {
        match &self.tasks {
            None => true,
            Some(tasks) => {
                let want = normalize(text);
                tasks.iter().any(|t| normalize(t) == want)
            }
        }
    }

    /// Whether a scene variant passes `variants`.
    pub fn matches_variant(&self, variant: &str) -> bool {
        self.variants
            .as_ref()
            .is_none_or(|vs| vs.iter().any(|v| v == variant))
    }

    /// Whether an SSv2 template passes `templates`.
    pub fn matches_template(&self, template: &str) -> bool {
        match &self.templates {
            None => true,
            Some(templates) => {
                let want = normalize_template(template);
                templates.iter().any(|t| normalize_template(t) == want)
            }
        }
    }

    /// Whether a robot episode is in the split (`tasks` and `variants`).
    pub fn matches(&self, record: &EpisodeRecord) -> bool {
        self.matches_task(&record.instruction) && self.matches_variant(&record.variant)
    }

    /// Whether a human video is in the split (`tasks` on its task text, and `templates`).
    pub fn matches_video(&self, video: &Ssv2Video) -> bool {
        self.matches_task(&video.text) && self.matches_template(&video.template)
    }

    /// The robot episodes in the split, in their order.
    pub fn apply<'a>(&self, records: &'a [EpisodeRecord]) -> Vec<&'a EpisodeRecord> {
        records.iter().filter(|r| self.matches(r)).collect()
    }

    /// The human videos in the split, in their order.
    pub fn apply_videos<'a>(&self, videos: &'a [Ssv2Video]) -> Vec<&'a Ssv2Video> {
        videos.iter().filter(|v| self.matches_video(v)).collect()
    }
}

/// A split with a name (e.g. a test variant).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NamedSplit {
    pub name: String,
    pub split: SplitSpec,
}

/// One generalisation experiment: which robot episodes and human videos to train on, and the
/// evaluation settings (task set × scene variant), one per test.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Experiment {
    pub name: String,
    /// Robot episodes to train on (successes and failures).
    pub train: SplitSpec,
    /// Human videos to train on.
    pub human: SplitSpec,
    /// Evaluation settings: the tasks and the scene variant of each test.
    pub test: Vec<NamedSplit>,
}

impl Experiment {
    /// Test splits that share a robot episode with the training split (empty for the presets on
    /// any data: each preset's train and test differ in their task sets or their variants).
    pub fn overlapping_tests(&self, records: &[EpisodeRecord]) -> Vec<String> {
        self.test
            .iter()
            .filter(|t| {
                records
                    .iter()
                    .any(|r| self.train.matches(r) && t.split.matches(r))
            })
            .map(|t| t.name.clone())
            .collect()
    }
}

/// The human videos of the paper's first `n` human tasks ([`PAPER_HUMAN_TEMPLATES`], `n` ≤ 12).
pub fn paper_human_tasks(n: usize) -> SplitSpec {
    let n = n.min(PAPER_HUMAN_TEMPLATES.len());
    SplitSpec::all().with_templates(&PAPER_HUMAN_TEMPLATES[..n])
}

/// Environment generalisation: robot videos of the 4 target tasks in the training scene; tests
/// on the same tasks in `test1`, `test2`, `test3`; human videos of the seven human tasks.
pub fn environment_generalisation() -> Experiment {
    Experiment {
        name: "environment_generalisation".into(),
        train: SplitSpec::all()
            .with_tasks(TARGET_TASKS)
            .with_variants([TRAIN_VARIANT]),
        human: paper_human_tasks(7),
        test: TEST_VARIANTS
            .iter()
            .map(|v| NamedSplit {
                name: (*v).to_string(),
                split: SplitSpec::all()
                    .with_tasks(TARGET_TASKS)
                    .with_variants([*v]),
            })
            .collect(),
    }
}

/// Task generalisation: robot videos of the 3 training tasks in the training scene, no robot
/// data of the targets; tests on the 4 target tasks in the training scene; human videos of the
/// seven human tasks (which include the targets).
pub fn task_generalisation() -> Experiment {
    Experiment {
        name: "task_generalisation".into(),
        train: SplitSpec::all()
            .with_tasks(TASK_GENERALISATION_TRAIN_TASKS)
            .with_variants([TRAIN_VARIANT]),
        human: paper_human_tasks(7),
        test: vec![NamedSplit {
            name: "targets".into(),
            split: SplitSpec::all()
                .with_tasks(TARGET_TASKS)
                .with_variants([TRAIN_VARIANT]),
        }],
    }
}

/// A preset by name: `environment_generalisation` (alias `env`) or `task_generalisation`
/// (alias `task`); `-ization` spellings and `-` for `_` are accepted.
pub fn preset(name: &str) -> Result<Experiment> {
    let key = name
        .trim()
        .to_lowercase()
        .replace('-', "_")
        .replace("ization", "isation");
    match key.as_str() {
        "environment_generalisation" | "env" | "environment" => Ok(environment_generalisation()),
        "task_generalisation" | "task" => Ok(task_generalisation()),
        _ => Err(Error::InvalidInput(format!(
            "unknown split preset {name:?} (known: environment_generalisation, \
             task_generalisation)"
        ))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rec(id: &str, instruction: &str, variant: &str) -> EpisodeRecord {
        EpisodeRecord {
            id: id.into(),
            instruction: instruction.into(),
            success: true,
            source: "scripted".into(),
            variant: variant.into(),
            seed: 0,
            frames: 1,
            height: 1,
            width: 1,
            path: format!("frames/{id}.png"),
            metadata: serde_json::Map::new(),
        }
    }

    fn video(id: &str, template: &str, text: &str) -> Ssv2Video {
        Ssv2Video {
            id: id.into(),
            label: text.into(),
            template: template.into(),
            placeholders: vec!["drawer".into()],
            text: text.into(),
        }
    }

    /// Every (task, variant) of the 7 paper tasks × 4 variants.
    fn grid() -> Vec<EpisodeRecord> {
        let tasks = TARGET_TASKS
            .iter()
            .chain(TASK_GENERALISATION_TRAIN_TASKS.iter());
        let mut v = Vec::new();
        for (i, t) in tasks.enumerate() {
            for variant in std::iter::once(TRAIN_VARIANT).chain(TEST_VARIANTS) {
                v.push(rec(&format!("{i}-{variant}"), t, variant));
            }
        }
        v
    }

    #[test]
    fn spec_filters_by_task_and_variant() {
        let records = vec![
            rec("a", "Closing  Drawer", "train"),
            rec("b", "closing drawer", "test1"),
            rec("c", "opening drawer", "train"),
        ];
        let ids = |v: Vec<&EpisodeRecord>| v.iter().map(|r| r.id.clone()).collect::<Vec<_>>();
        assert_eq!(ids(SplitSpec::all().apply(&records)), ["a", "b", "c"]);
        let s = SplitSpec::all().with_tasks(["closing drawer"]);
        assert_eq!(ids(s.apply(&records)), ["a", "b"]);
        let s = s.with_variants(["train"]);
        assert_eq!(ids(s.apply(&records)), ["a"]);
        let s = SplitSpec::all().with_variants(["train"]);
        assert_eq!(ids(s.apply(&records)), ["a", "c"]);
        // Variants compare exactly.
        assert!(SplitSpec::all()
            .with_variants(["Train"])
            .apply(&records)
            .is_empty());
        assert!(SplitSpec::all()
            .with_tasks(Vec::<String>::new())
            .apply(&records)
            .is_empty());
    }

    #[test]
    fn spec_filters_videos_by_text_and_template() {
        let videos = vec![
            video("1", "Closing [something]", "Closing drawer"),
            video("2", "Opening [something]", "Opening drawer"),
            video("3", "Closing [something]", "Closing box"),
        ];
        let ids = |v: Vec<&Ssv2Video>| v.iter().map(|r| r.id.clone()).collect::<Vec<_>>();
        let s = SplitSpec::all().with_tasks(["closing drawer"]);
        assert_eq!(ids(s.apply_videos(&videos)), ["1"]);
        let s = SplitSpec::all().with_templates(["Closing [Something]"]);
        assert_eq!(ids(s.apply_videos(&videos)), ["1", "3"]);
        // The labels-file spelling of a template (no brackets) also matches.
        let s = SplitSpec::all().with_templates(["Closing something"]);
        assert_eq!(ids(s.apply_videos(&videos)), ["1", "3"]);
        // Variants do not apply to human videos.
        let s = SplitSpec::all().with_variants(["test1"]);
        assert_eq!(s.apply_videos(&videos).len(), 3);
        assert_eq!(paper_human_tasks(7).apply_videos(&videos).len(), 3);
        assert_eq!(paper_human_tasks(1).apply_videos(&videos).len(), 2);
    }

    #[test]
    fn serde_round_trip_and_unknown_fields() {
        let s: SplitSpec = serde_json::from_str(r#"{"variants": ["test2"]}"#).unwrap();
        assert_eq!(s, SplitSpec::all().with_variants(["test2"]));
        assert_eq!(
            serde_json::from_str::<SplitSpec>("{}").unwrap(),
            SplitSpec::all()
        );
        assert!(serde_json::from_str::<SplitSpec>(r#"{"variant": ["x"]}"#).is_err());
        let e = environment_generalisation();
        let back: Experiment = serde_json::from_str(&serde_json::to_string(&e).unwrap()).unwrap();
        assert_eq!(back, e);
        assert_eq!(serde_json::to_string(&SplitSpec::all()).unwrap(), "{}");
    }

    #[test]
    fn environment_generalisation_preset() {
        let e = environment_generalisation();
        let records = grid();
        let train = e.train.apply(&records);
        assert_eq!(train.len(), 4);
        assert!(train.iter().all(|r| r.variant == "train"));
        assert!(train
            .iter()
            .all(|r| TARGET_TASKS.contains(&r.instruction.as_str())));
        let names: Vec<&str> = e.test.iter().map(|t| t.name.as_str()).collect();
        assert_eq!(names, ["test1", "test2", "test3"]);
        for t in &e.test {
            let sel = t.split.apply(&records);
            assert_eq!(sel.len(), 4);
            assert!(sel.iter().all(|r| r.variant == t.name));
        }
        assert!(e.overlapping_tests(&records).is_empty());
        assert_eq!(e.human.templates.as_ref().map(Vec::len), Some(7));
    }

    #[test]
    fn task_generalisation_preset() {
        let e = task_generalisation();
        let records = grid();
        let train = e.train.apply(&records);
        assert_eq!(train.len(), 3);
        assert!(train.iter().all(|r| r.variant == "train"));
        for r in &train {
            assert!(TASK_GENERALISATION_TRAIN_TASKS.contains(&r.instruction.as_str()));
            assert!(!TARGET_TASKS.contains(&r.instruction.as_str()));
        }
        assert_eq!(e.test.len(), 1);
        let test = e.test[0].split.apply(&records);
        assert_eq!(test.len(), 4);
        assert!(test.iter().all(|r| r.variant == "train"));
        assert!(e.overlapping_tests(&records).is_empty());
        // A split that does overlap is reported.
        let mut bad = e.clone();
        bad.test[0].split = SplitSpec::all().with_tasks(["opening drawer"]);
        assert_eq!(bad.overlapping_tests(&records), ["targets"]);
    }

    #[test]
    fn presets_by_name() {
        assert_eq!(preset("env").unwrap(), environment_generalisation());
        assert_eq!(
            preset("Environment-Generalization").unwrap(),
            environment_generalisation()
        );
        assert_eq!(
            preset("task_generalisation").unwrap(),
            task_generalisation()
        );
        assert!(preset("nope").unwrap_err().to_string().contains("nope"));
        assert_eq!(
            normalize("  Pushing   cup\tfrom LEFT to right "),
            "pushing cup from left to right"
        );
        assert_eq!(
            normalize_template("Pushing [Something] with [something]"),
            "pushing something with something"
        );
    }
}
