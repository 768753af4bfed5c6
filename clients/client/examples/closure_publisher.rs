//! Publishes synthetic `LoopClosure` messages on a pipeline's `{prefix}/closures` service at a
//! fixed rate, the way the mapper does (one `send_copy` per closure, then a `CLOSURE` event on
//! `{prefix}/map/updates`), to measure a client's delivery at a given closure rate
//! (`clients/python/bench.py closures`). Closure `i` has `query_seq = i`, so a receiver counts
//! what it missed. Run without a mapper on the prefix (it would be a second publisher).
//!
//! ```sh
//! cargo run --release -p dejavu-client --example closure_publisher -- CONFIG RATE COUNT
//! ```

use std::path::PathBuf;
use std::time::Duration;

use dejavu_protocol::{Endpoint, update_event};
use dejavu_protocol::{LoopClosure, Name, PROTOCOL_VERSION, Ports, decision, matcher, now_ns};
use iceoryx2::prelude::EventId;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [config, rate, count] = args.as_slice() else {
        return Err("usage: closure_publisher CONFIG RATE_PER_S COUNT".into());
    };
    let endpoint = Endpoint::load(&PathBuf::from(config))?;
    let rate: f64 = rate.parse().map_err(|e| format!("RATE '{rate}': {e}"))?;
    let count: u64 = count.parse().map_err(|e| format!("COUNT '{count}': {e}"))?;
    if !(rate.is_finite() && rate > 0.0) {
        return Err(format!("RATE {rate} must be a positive number of closures per second").into());
    }
    let ports = Ports::new(&endpoint, &format!("dejavu-closure-publisher-{}", std::process::id()))?;
    let publisher = ports.closure_publisher()?;
    let updates = ports.notifier(&ports.names.map_updates())?;
    let layer = Name::new("bench")?;
    let period_ns = (1e9 / rate) as u64;
    let start = now_ns();
    let mut late_max_ns = 0u64;
    for i in 0..count {
        let due = start + i * period_ns;
        let now = now_ns();
        if now < due {
            std::thread::sleep(Duration::from_nanos(due - now));
        } else {
            late_max_ns = late_max_ns.max(now - due);
        }
        let sent = now_ns();
        let c = LoopClosure {
            version: PROTOCOL_VERSION,
            status: decision::ACCEPTED,
            query_seq: i,
            match_seq: i / 2,
            distance: 0.5,
            confidence: 1.0,
            matcher: matcher::SINGLE,
            query_stamp_ns: sent,
            frame_sent_ns: sent,
            sent_ns: sent,
            layer,
            ..Default::default()
        };
        publisher.send_copy(c).map_err(|e| format!("closure {i}: send: {e:?}"))?;
        updates
            .notify_with_custom_event_id(EventId::new(update_event::CLOSURE))
            .map_err(|e| format!("closure {i}: notify: {e:?}"))?;
    }
    let secs = (now_ns() - start) as f64 / 1e9;
    println!(
        "sent {count} closures in {secs:.3} s ({:.1} per s; target {rate}; latest send {:.3} ms behind schedule)",
        count as f64 / secs,
        late_max_ns as f64 / 1e6
    );
    Ok(())
}
