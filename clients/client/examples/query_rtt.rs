//! `query_seq` round trips of the Rust client against a running mapper, one after the other:
//! the baseline the Python client's figure is compared with (scripts/bench-python-client.sh).
//!
//! ```sh
//! cargo run --release -p dejavu-client --example query_rtt -- CONFIG SEQ COUNT
//! ```

use std::path::PathBuf;
use std::time::{Duration, Instant};

use dejavu_client::{Client, Endpoint};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [config, seq, count] = args.as_slice() else {
        return Err("usage: query_rtt CONFIG SEQ COUNT".into());
    };
    let endpoint = Endpoint::load(&PathBuf::from(config))?;
    let seq: u64 = seq.parse().map_err(|e| format!("SEQ '{seq}': {e}"))?;
    let count: usize = count.parse().map_err(|e| format!("COUNT '{count}': {e}"))?;
    if count == 0 {
        return Err("COUNT must be at least 1".into());
    }
    let client =
        Client::connect_queries(&endpoint, &format!("dejavu-query-rtt-{}", std::process::id()))?;
    let timeout = Duration::from_secs(5);
    for _ in 0..100 {
        client.query_seq(seq, 5, timeout)?;
    }
    let mut us: Vec<f64> = Vec::with_capacity(count);
    let mut frames = 0;
    for _ in 0..count {
        let t = Instant::now();
        let r = client.query_seq(seq, 5, timeout)?;
        us.push(t.elapsed().as_secs_f64() * 1e6);
        frames = r.stats.frames;
    }
    us.sort_by(f64::total_cmp);
    let p = |q: f64| us[((q * (count - 1) as f64).round() as usize).min(count - 1)];
    println!(
        "Rust query_seq({seq}, k=5) round trip over {count} queries (map of {frames} frames): p50 {:.0} us, p90 {:.0} us, p99 {:.0} us, max {:.0} us",
        p(0.5),
        p(0.9),
        p(0.99),
        us[count - 1]
    );
    Ok(())
}
