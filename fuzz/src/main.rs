//! `dejavu-fuzz`: a fuzz harness on stable Rust for the parsers that read files a user (or an
//! attacker) hands the service: Caffe prototxt, binary caffemodel (and mean binaryproto),
//! safetensors weights, the map file, the message headers read from shared memory, ROS 2 bags
//! (MCAP) and their CDR image messages. See `docs/LIMITS.md` (Fuzzing) and `scripts/fuzz.sh`.
//!
//! `dejavu-fuzz run PARSER|all --seconds S` supervises worker processes that run mutated seed
//! inputs (deterministic from `--seed`) through the parser. A panic is caught in the worker; an
//! abort (an allocation past `--mem-mb` is refused, which aborts), a stack overflow or a hang
//! kills or stalls the worker, and the supervisor saves the input that did it. Every finding's
//! input lands in `OUT/crashes/`; `dejavu-fuzz replay PARSER FILE...` runs saved inputs again.

mod alloc;
mod mutate;
mod ros;
mod supervise;
mod targets;
mod wire;
mod worker;

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};

use crate::targets::{Parser, Target};

#[global_allocator]
static ALLOC: alloc::CappedAlloc = alloc::CappedAlloc::new();

const USAGE: &str = "usage:
  dejavu-fuzz run PARSER|all [--seconds S] [--inputs N] [--seed N] [--jobs J] [--out DIR] [--mem-mb M] [--hang-s S]
  dejavu-fuzz replay PARSER FILE...
parsers: prototxt, caffemodel, safetensors, mapfile, headers, bag, cdr";

fn main() -> ExitCode {
    match real_main() {
        Ok(code) => code,
        Err(e) => {
            eprintln!("dejavu-fuzz: {e:#}");
            ExitCode::from(2)
        }
    }
}

/// `--name value` options after the positional arguments.
struct Opts {
    positional: Vec<String>,
    named: Vec<(String, String)>,
}

impl Opts {
    fn parse(args: &[String]) -> anyhow::Result<Opts> {
        let (mut positional, mut named) = (Vec::new(), Vec::new());
        let mut it = args.iter();
        while let Some(a) = it.next() {
            if let Some(name) = a.strip_prefix("--") {
                let v = it.next().with_context(|| format!("--{name} needs a value\n{USAGE}"))?;
                named.push((name.to_owned(), v.clone()));
            } else {
                positional.push(a.clone());
            }
        }
        Ok(Opts { positional, named })
    }
    fn get<T: std::str::FromStr>(&self, name: &str, default: T) -> anyhow::Result<T> {
        match self.named.iter().rev().find(|(n, _)| n == name) {
            None => Ok(default),
            Some((_, v)) => v.parse().map_err(|_| anyhow::anyhow!("--{name}: bad value '{v}'")),
        }
    }
}

fn parser(name: &str) -> anyhow::Result<Parser> {
    Parser::from_name(name).with_context(|| format!("unknown parser '{name}'\n{USAGE}"))
}

fn real_main() -> anyhow::Result<ExitCode> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let Some((mode, rest)) = args.split_first() else { bail!("{USAGE}") };
    let o = Opts::parse(rest)?;
    match mode.as_str() {
        "run" => {
            let Some(which) = o.positional.first() else { bail!("{USAGE}") };
            let parsers = if which == "all" { Parser::ALL.to_vec() } else { vec![parser(which)?] };
            let mut any = false;
            for p in parsers {
                let a = supervise::RunArgs {
                    parser: p,
                    seconds: o.get("seconds", 60.0)?,
                    max_inputs: o.get("inputs", u64::MAX)?,
                    seed: o.get("seed", 1)?,
                    jobs: o.get("jobs", 1)?,
                    out: o.get("out", PathBuf::from("target/fuzz"))?,
                    mem_mb: o.get("mem-mb", 1024)?,
                    hang_s: o.get("hang-s", 10)?,
                };
                let summary = supervise::run(&a)?;
                summary.print(a.seed, a.jobs);
                any |= !summary.findings.is_empty();
            }
            Ok(if any { ExitCode::from(1) } else { ExitCode::SUCCESS })
        }
        "worker" => {
            let Some(which) = o.positional.first() else { bail!("{USAGE}") };
            let target = Target::new(parser(which)?)?;
            // the cap applies to the parser's work, not to building the seeds
            ALLOC.set_cap(o.get::<usize>("mem-mb", 1024)?.saturating_mul(1 << 20));
            worker::run(worker::WorkerArgs {
                target,
                seed: o.get("seed", 1)?,
                start: o.get("start", 0)?,
                stride: o.get("stride", 1)?,
                end: o.get("end", u64::MAX)?,
                deadline: Instant::now() + Duration::from_millis(o.get("deadline-ms", 60_000)?),
                current: o.get("current", PathBuf::from("target/fuzz/current.bin"))?,
                crashes: o.get("crashes", PathBuf::from("target/fuzz/crashes"))?,
            })?;
            Ok(ExitCode::SUCCESS)
        }
        "replay" => {
            let Some((which, files)) = o.positional.split_first() else { bail!("{USAGE}") };
            let target = Target::new(parser(which)?)?;
            ALLOC.set_cap(o.get::<usize>("mem-mb", 1024)?.saturating_mul(1 << 20));
            let mut bad = false;
            for f in files {
                let input = std::fs::read(f).with_context(|| format!("reading {f}"))?;
                match std::panic::catch_unwind(|| target.run(&input)) {
                    Ok(Ok(())) => println!("{f}: ok"),
                    Ok(Err(problem)) => {
                        bad = true;
                        println!("{f}: {problem}");
                    }
                    Err(_) => {
                        bad = true;
                        println!("{f}: panicked");
                    }
                }
            }
            Ok(if bad { ExitCode::from(1) } else { ExitCode::SUCCESS })
        }
        _ => bail!("{USAGE}"),
    }
}
