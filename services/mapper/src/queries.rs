//! Answering: k-nearest queries by seq or by descriptor, and the map's statistics with the
//! per-stage latency summaries.

use anyhow::{Result, anyhow};
use dejavu_protocol::{
    MapStats, Match, Name, QueryKind, ResponseHeader, STATS_WRITE_BLOCKED, now_ns, status,
    update_event,
};
use dejavu_telemetry::Stage;
use tracing::warn;

use crate::Mapper;

type ActiveRequest<'a> = iceoryx2::active_request::ActiveRequest<
    dejavu_protocol::Ipc,
    [f32],
    dejavu_protocol::QueryHeader,
    [Match],
    ResponseHeader,
>;

impl Mapper {
    pub(crate) fn serve_queries(
        &mut self,
        server: &dejavu_protocol::ports::QueryServer,
    ) -> Result<()> {
        while let Some(req) = server.receive().map_err(|e| anyhow!("query receive: {e:?}"))? {
            self.on_query(&req)?;
        }
        Ok(())
    }

    /// The map's statistics, and with `stages` (a Stats query) the per-stage latency
    /// summaries: each walks its histogram's buckets (about a quarter of a millisecond for all
    /// of them on a 2-core VM, as long as a query's search), so a k-NN answer carries none.
    pub(crate) fn stats(&self, stages: bool) -> (MapStats, Vec<dejavu_protocol::StageStat>) {
        let (frames, dim, first, last, layer) = match &self.map {
            Some(d) => {
                let (f, l) = d.map().seq_range().unwrap_or((0, 0));
                (d.map().len() as u64, d.map().dim() as u32, f, l, d.map().spec().layer.clone())
            }
            None => (0, 0, 0, 0, self.cfg.mapper.layer.clone()),
        };
        let s = MapStats {
            frames,
            closures: self.closures,
            rejected: self.rejected,
            received: self.received,
            dim,
            first_seq: first,
            last_seq: last,
            frames_per_s: self.hist.frames_per_second().unwrap_or(0.0),
            model: Name::truncated(&self.model),
            layer: Name::truncated(&layer),
            duplicates: self.duplicates,
            gaps: self.gaps,
            skipped: self.skipped,
            not_stored: self.not_stored,
            flags: if self.blocked.is_some() { STATS_WRITE_BLOCKED } else { 0 },
        };
        if !stages {
            return (s, Vec::new());
        }
        (s, self.hist.summaries().into_iter().map(Into::into).collect())
    }

    pub(crate) fn on_query(&mut self, req: &ActiveRequest<'_>) -> Result<()> {
        let q = *req.user_header();
        let t0 = now_ns();
        let result: Result<Vec<Match>, (u32, String)> = (|| {
            q.check_version().map_err(|e| (status::VERSION, e.to_string()))?;
            let kind = QueryKind::from_code(q.kind)
                .ok_or((status::BAD_REQUEST, format!("unknown query kind {}", q.kind)))?;
            if kind == QueryKind::Stats {
                return Ok(Vec::new());
            }
            if q.k == 0 || q.k > self.cfg.mapper.k_max {
                return Err((
                    status::BAD_REQUEST,
                    format!("k = {} must be 1..={} (mapper.k_max)", q.k, self.cfg.mapper.k_max),
                ));
            }
            let Some(dm) = self.map.as_ref() else {
                return Err((status::UNKNOWN_SEQ, format!("the map is empty; no seq {}", q.seq)));
            };
            let found = match kind {
                QueryKind::BySeq => dm
                    .map()
                    .knn_by_seq(q.seq, q.k as usize, self.cfg.mapper.exclude_window)
                    .map_err(|e| (status::UNKNOWN_SEQ, e.to_string()))?,
                _ => {
                    let d = req.payload();
                    if d.len() != dm.map().dim() {
                        return Err((
                            status::WRONG_DIM,
                            format!(
                                "descriptor has {} values, the map holds {}-d descriptors",
                                d.len(),
                                dm.map().dim()
                            ),
                        ));
                    }
                    if let Some(i) = d.iter().position(|v| !v.is_finite()) {
                        return Err((
                            status::NOT_FINITE,
                            format!("descriptor value {i} is not finite"),
                        ));
                    }
                    dm.map()
                        .knn_by_descriptor(d, q.k as usize)
                        .map_err(|e| (status::BAD_REQUEST, e.to_string()))?
                }
            };
            Ok(found
                .into_iter()
                .map(|m| Match {
                    seq: m.seq,
                    stamp_ns: m.timestamp_ns,
                    distance: m.distance,
                    _pad: 0,
                })
                .collect())
        })();
        if q.kind != QueryKind::Stats.code() {
            self.hist.record_ns(Stage::Search, now_ns() - t0);
        }
        let (stats, stages) = self.stats(q.kind == QueryKind::Stats.code());
        let (mut header, matches) = match result {
            Ok(v) => (ResponseHeader::ok(), v),
            Err((code, msg)) => {
                warn!("query {:?} seq {} refused: {msg}", q.kind, q.seq);
                (ResponseHeader::error(code, &msg), Vec::new())
            }
        };
        header.stats = stats;
        header.stage_count = stages.len().min(header.stages.len()) as u32;
        for (slot, s) in header.stages.iter_mut().zip(stages) {
            *slot = s;
        }
        let mut resp =
            req.loan_slice_uninit(matches.len()).map_err(|e| anyhow!("loan response: {e:?}"))?;
        *resp.user_header_mut() = header;
        let resp = resp.write_from_fn(|i| matches.get(i).copied().unwrap_or_default());
        if let Err(e) = resp.send() {
            warn!("response not delivered (client gone?): {e:?}");
        }
        self.notify(update_event::RESPONSE);
        Ok(())
    }
}
