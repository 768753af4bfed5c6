//! `dejavu watch --config FILE [--all] [--json] [--acks]`: prints loop closures as the mapper
//! publishes them; with `--all` also the rejected candidates (every tested frame that closed no
//! loop, with its best place and why); with `--json` one JSON object per line.

use std::io::Write;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::Result;
use dejavu_client::{Client, LoopClosure, MapAck, Options};
use dejavu_config::Config;
use dejavu_protocol::{NO_SEQ, NO_SESSION, matcher};
use serde_json::{Value, json};

#[derive(clap::Args)]
pub struct Args {
    /// Pipeline configuration (its system.prefix names the pipeline).
    #[arg(long)]
    pub config: PathBuf,
    /// Also print the rejected candidates (`{prefix}/candidates`) with their status.
    #[arg(long)]
    pub all: bool,
    /// One JSON object per line (`"kind": "closure" | "candidate" | "ack"`), for scripts and
    /// log shippers.
    #[arg(long)]
    pub json: bool,
    /// Also print map acknowledgements.
    #[arg(long)]
    pub acks: bool,
}

pub fn run(a: Args) -> Result<()> {
    let cfg = Config::load(&a.config)?;
    let opts = Options { candidates: a.all, ..Options::ALL };
    let client = Client::connect_with(
        &cfg.endpoint(),
        &format!("dejavu-watch-{}", std::process::id()),
        opts,
    )?;
    eprintln!(
        "watching loop closures on '{p}/closures'{} (Ctrl-C to stop)",
        if a.all {
            format!(" and rejected candidates on '{}/candidates'", cfg.system.prefix)
        } else {
            String::new()
        },
        p = cfg.system.prefix
    );
    let mut out = std::io::stdout().lock();
    while client.wait(Duration::from_secs(1))? {
        // candidates first: a pass publishes its frames in seq order on both services
        let mut decisions = client.closures()?;
        if a.all {
            decisions.extend(client.candidates()?);
            decisions.sort_by_key(|c| (c.query_seq, c.sent_ns));
        }
        for c in &decisions {
            let line = if a.json { json_line(c).to_string() } else { text_line(c) };
            writeln!(out, "{line}")?;
        }
        let acks = client.acks()?;
        if a.acks {
            for k in &acks {
                let line = if a.json {
                    ack_json(k).to_string()
                } else {
                    format!("ack: seq {} map_len {} flags {:#x}", k.seq, k.map_len, k.flags)
                };
                writeln!(out, "{line}")?;
            }
        }
        out.flush()?;
    }
    Ok(())
}

fn latency_ms(c: &LoopClosure) -> f64 {
    c.sent_ns.saturating_sub(c.frame_sent_ns) as f64 / 1e6
}

/// `closure: frame Q -> frame M distance D confidence C ...` (or `candidate: ... status S`).
pub fn text_line(c: &LoopClosure) -> String {
    let kind = if c.is_accepted() { "closure" } else { "candidate" };
    let Some(m) = c.matched() else {
        return format!("{kind}: frame {} -> none ({})", c.query_seq, c.status_name());
    };
    let mut s = format!(
        "{kind}: frame {} -> frame {m} distance {:.5} confidence {:.4}",
        c.query_seq, c.distance, c.confidence
    );
    if c.matcher == matcher::SEQUENCE {
        s.push_str(&format!(
            " score {:.4} velocity {:.2} length {}",
            c.score, c.velocity, c.length
        ));
    }
    if !c.is_accepted() {
        s.push_str(&format!(" status {}", c.status_name()));
    }
    if c.cross_session() {
        s.push_str(&format!(" across sessions {} -> {}", c.query_session, c.match_session));
    }
    s.push_str(&format!(" (latency {:.2} ms from frame publish)", latency_ms(c)));
    s
}

/// Finite numbers as numbers, others (an infinite `log_expected_false`) as null.
fn num(v: f64) -> Value {
    serde_json::Number::from_f64(v).map_or(Value::Null, Value::Number)
}

/// Every field of a decision, one JSON object.
pub fn json_line(c: &LoopClosure) -> Value {
    json!({
        "kind": if c.is_accepted() { "closure" } else { "candidate" },
        "query_seq": c.query_seq,
        "match_seq": if c.match_seq == NO_SEQ { Value::Null } else { json!(c.match_seq) },
        "status": c.status_name(),
        "status_code": c.status,
        "matcher": matcher::name(c.matcher),
        "distance": num(f64::from(c.distance)),
        "score": num(f64::from(c.score)),
        "confidence": num(c.confidence),
        "log_expected_false": num(c.log_expected_false),
        "velocity": num(f64::from(c.velocity)),
        "length": c.length,
        "z": num(f64::from(c.z)),
        "support_z": num(f64::from(c.support_z)),
        "query_stamp_ns": c.query_stamp_ns,
        "match_stamp_ns": c.match_stamp_ns,
        "frame_sent_ns": c.frame_sent_ns,
        "sent_ns": c.sent_ns,
        "latency_ms": num(latency_ms(c)),
        "layer": c.layer.as_str(),
        "query_session": c.query_session,
        "match_session": if c.match_session == NO_SESSION { Value::Null } else { json!(c.match_session) },
        "cross_session": c.cross_session(),
    })
}

fn ack_json(k: &MapAck) -> Value {
    json!({ "kind": "ack", "seq": k.seq, "map_len": k.map_len, "last_seq": k.last_seq, "flags": k.flags })
}

#[cfg(test)]
mod tests {
    use super::*;
    use dejavu_client::decision;

    #[test]
    fn lines_carry_every_field() {
        let c = LoopClosure {
            status: decision::ACCEPTED,
            query_seq: 150,
            match_seq: 39,
            distance: 0.61,
            score: -1.5,
            confidence: 0.999,
            log_expected_false: -7.0,
            velocity: 1.0,
            length: 12,
            matcher: matcher::SEQUENCE,
            ..Default::default()
        };
        let t = text_line(&c);
        assert!(
            t.starts_with("closure: frame 150 -> frame 39 distance 0.61000 confidence 0.9990"),
            "{t}"
        );
        assert!(t.contains("velocity 1.00 length 12") && !t.contains("status"), "{t}");
        let j = json_line(&c);
        assert_eq!((j["kind"].as_str(), j["match_seq"].as_u64()), (Some("closure"), Some(39)));
        assert_eq!(
            (j["status"].as_str(), j["matcher"].as_str()),
            (Some("accepted"), Some("sequence"))
        );
        assert_eq!(j["length"].as_u64(), Some(12));
        assert_eq!(j["cross_session"].as_bool(), Some(false));
        let x = LoopClosure { query_session: 1, match_session: 0, ..c };
        assert!(text_line(&x).contains("across sessions 1 -> 0"), "{}", text_line(&x));
        let j = json_line(&x);
        assert_eq!(
            (
                j["query_session"].as_u64(),
                j["match_session"].as_u64(),
                j["cross_session"].as_bool()
            ),
            (Some(1), Some(0), Some(true))
        );
        let r = LoopClosure {
            status: decision::INSIDE_EXCLUSION_WINDOW,
            query_seq: 3,
            match_seq: NO_SEQ,
            log_expected_false: f64::INFINITY,
            ..c
        };
        assert_eq!(text_line(&r), "candidate: frame 3 -> none (inside_exclusion_window)");
        let j = json_line(&r);
        assert!(j["match_seq"].is_null() && j["log_expected_false"].is_null(), "{j}");
        let r = LoopClosure { match_session: NO_SESSION, ..r };
        assert!(json_line(&r)["match_session"].is_null());
        assert_eq!(j["kind"].as_str(), Some("candidate"));
        let line = j.to_string();
        assert!(!line.contains('\n'), "one line: {line}");
    }
}
