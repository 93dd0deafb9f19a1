//! `a2r dataset …`: summarise, checksum and synthesise robot-episode datasets (the format of
//! `adapt2reward_train::data::episodes`, documented in docs/datasets.md).
use std::io::Write;
use std::path::PathBuf;

use adapt2reward_train::data::episodes::{
    write_synthetic, Counts, EpisodeDataset, Summary, SynthOptions,
};
use adapt2reward_train::data::splits;
use anyhow::Context;
use rayon::prelude::*;
use serde::Serialize;

#[derive(clap::Subcommand)]
pub enum DatasetCmd {
    /// Count episodes per task, scene variant, success and source.
    Summary {
        /// Dataset directory (holds episodes.jsonl).
        dir: PathBuf,
        /// Print JSON instead of a table.
        #[arg(long)]
        json: bool,
        /// Also count the train and test splits of a preset: environment_generalisation or
        /// task_generalisation.
        #[arg(long)]
        preset: Option<String>,
    },
    /// Print one JSON line per episode with the sha256 of its raw RGB frames.
    ///
    /// Each line is {"id", "frames", "height", "width", "sha256"}, the hash taken over the
    /// decoded bytes uint8[frames, height, width, 3] (so it does not depend on the PNG encoder).
    Checksum {
        /// Dataset directory (holds episodes.jsonl).
        dir: PathBuf,
    },
    /// Write a small synthetic dataset (a square sliding left or right) to a new directory.
    ///
    /// Deterministic in --seed; see `adapt2reward_train::data::episodes::write_synthetic`.
    Synth {
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 8)]
        episodes: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long, default_value_t = 8)]
        frames: usize,
        #[arg(long, default_value_t = 32)]
        height: usize,
        #[arg(long, default_value_t = 48)]
        width: usize,
    },
}

/// One line of `a2r dataset checksum`.
#[derive(Serialize)]
struct ChecksumLine<'a> {
    id: &'a str,
    frames: usize,
    height: usize,
    width: usize,
    sha256: String,
}

#[derive(Serialize)]
struct SplitSummary {
    name: String,
    summary: Summary,
}

#[derive(Serialize)]
struct SummaryReport {
    dir: PathBuf,
    summary: Summary,
    #[serde(skip_serializing_if = "Vec::is_empty")]
    splits: Vec<SplitSummary>,
}

fn counts_line(c: &Counts) -> String {
    format!(
        "{:>6} episodes {:>6} successes {:>6} failures",
        c.episodes, c.successes, c.failures
    )
}

fn print_table(out: &mut impl Write, title: &str, s: &Summary) -> std::io::Result<()> {
    writeln!(
        out,
        "{title}: {} (frames {})",
        counts_line(&s.total).trim_start(),
        s.frames
    )?;
    let groups = [
        ("instruction", &s.by_instruction),
        ("variant", &s.by_variant),
        ("source", &s.by_source),
    ];
    for (name, map) in groups {
        writeln!(out, "  by {name}:")?;
        let width = map.keys().map(|k| k.chars().count()).max().unwrap_or(0);
        for (k, c) in map {
            writeln!(out, "    {k:<width$}  {}", counts_line(c))?;
        }
    }
    Ok(())
}

/// Runs a `dataset` subcommand. A closed stdout (e.g. `| head`) ends it quietly.
pub fn run(cmd: DatasetCmd) -> anyhow::Result<()> {
    match run_inner(cmd) {
        Err(e)
            if e.downcast_ref::<std::io::Error>()
                .is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe) =>
        {
            Ok(())
        }
        other => other,
    }
}

fn run_inner(cmd: DatasetCmd) -> anyhow::Result<()> {
    let stdout = std::io::stdout();
    let mut out = stdout.lock();
    match cmd {
        DatasetCmd::Summary { dir, json, preset } => {
            let ds = EpisodeDataset::open(&dir)?;
            let mut report = SummaryReport {
                dir: dir.clone(),
                summary: ds.summary(),
                splits: Vec::new(),
            };
            if let Some(name) = preset {
                let exp = splits::preset(&name)?;
                report.splits.push(SplitSummary {
                    name: format!("{}/train", exp.name),
                    summary: Summary::of(exp.train.apply(ds.records())),
                });
                for t in &exp.test {
                    report.splits.push(SplitSummary {
                        name: format!("{}/test/{}", exp.name, t.name),
                        summary: Summary::of(t.split.apply(ds.records())),
                    });
                }
            }
            if json {
                serde_json::to_writer_pretty(&mut out, &report)?;
                writeln!(out)?;
            } else {
                print_table(&mut out, &dir.display().to_string(), &report.summary)?;
                for s in &report.splits {
                    print_table(&mut out, &s.name, &s.summary)?;
                }
            }
        }
        DatasetCmd::Checksum { dir } => {
            let ds = EpisodeDataset::open(&dir)?;
            let lines: Vec<anyhow::Result<String>> = ds
                .records()
                .par_iter()
                .map(|r| {
                    let frames = ds.load_frames(r)?;
                    let line = ChecksumLine {
                        id: &r.id,
                        frames: frames.t,
                        height: frames.h,
                        width: frames.w,
                        sha256: frames.sha256_hex(),
                    };
                    Ok(serde_json::to_string(&line)?)
                })
                .collect();
            for line in lines {
                writeln!(out, "{}", line?)?;
            }
        }
        DatasetCmd::Synth {
            out: dir,
            episodes,
            seed,
            frames,
            height,
            width,
        } => {
            let opts = SynthOptions {
                episodes,
                seed,
                frames,
                height,
                width,
            };
            let records = write_synthetic(&dir, &opts)
                .with_context(|| format!("writing a synthetic dataset to {}", dir.display()))?;
            eprintln!(
                "wrote {} synthetic episodes to {}",
                records.len(),
                dir.display()
            );
        }
    }
    out.flush()?;
    Ok(())
}
