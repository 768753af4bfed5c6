//! Deciding: the loop test of stored frames in batches, and the publication of each decision
//! (a closure or a rejected candidate) with its frame's stage latencies.

use anyhow::{Result, anyhow};
use dejavu_index::{InsertError, MapFileError};
use dejavu_protocol::{DescriptorHeader, LoopClosure, Name, now_ns, update_event};
use dejavu_telemetry::Stage;
use iceoryx2::prelude::*;
use tracing::{debug, info, warn};

use crate::{Mapper, Pending, loops};

impl Mapper {
    /// The loop test of stored frames ([`loops::Rule::decide`], one pass over the map), then per
    /// frame its decision (a closure, or a rejected candidate) and its stage latencies. Each
    /// frame's search stage is the batch's search time: that is how long it waited for it.
    pub(crate) fn test_loops(&mut self, pending: Vec<Pending>) -> Result<()> {
        if pending.is_empty() {
            return Ok(());
        }
        let Some(dm) = self.map.as_mut() else { return Ok(()) };
        let frames: Vec<loops::Frame<'_>> = pending
            .iter()
            .map(|p| loops::Frame { seq: p.seq, unstored: p.unstored.as_deref() })
            .collect();
        let t1 = now_ns();
        let found = self.rule.decide(dm.map(), &frames, self.cfg.mapper.exclude_window);
        let search_ns = now_ns().saturating_sub(t1);
        match found {
            Ok(found) => {
                let mut headers = std::mem::take(&mut self.awaiting);
                headers.extend(pending.iter().map(|p| (p.h, t1)));
                self.publish(&found, &headers)?;
                // keep the headers of the frames still waiting for their decision (the first
                // of each seq: a duplicate's comes later); `waiting` is in the order the frames
                // were decided, not always by seq (a frame not stored, sent again after a
                // restart, follows the replay's last frames), and at most 2 x lookahead long
                let waiting = self.rule.waiting();
                let base = self.session.as_ref().map_or(0, |s| s.seq_base);
                for (h, tested) in headers {
                    let seq = base + h.seq;
                    if waiting.contains(&seq)
                        && !self.awaiting.iter().any(|(a, _)| base + a.seq == seq)
                    {
                        self.awaiting.push((h, tested));
                    }
                }
            }
            Err(e) => warn!(
                first = pending.first().map(|p| p.seq),
                frames = pending.len(),
                "loop test: {e}"
            ),
        }
        for p in &pending {
            let h = &p.h;
            self.hist.record_ns(Stage::Search, search_ns);
            // stages stamped upstream, carried in the header
            self.hist.record_ns(Stage::Decode, h.decode_ns);
            if h.frame_publish_ns > 0 {
                self.hist.record_ns(Stage::FramePublish, h.frame_publish_ns);
            }
            let (queue_wait, transport) = dejavu_telemetry::split_transport(
                h.frame_sent_ns,
                h.extractor_idle_ns,
                h.frame_received_ns,
            );
            self.hist.record_ns(Stage::QueueWait, queue_wait);
            self.hist.record_ns(Stage::Transport, transport);
            self.hist.record_ns(Stage::Preprocess, h.preprocess_ns);
            self.hist.record_ns(Stage::Forward, h.forward_ns);
            if h.prev_publish_ns > 0 {
                self.hist.record_ns(Stage::DescriptorPublish, h.prev_publish_ns);
            }
            self.hist.record_frame(p.recv);
        }
        Ok(())
    }

    /// Decides and publishes the frames still waiting for the sequence matcher's look-ahead,
    /// with the lines as they are: at the end of the stream and when the mapper stops.
    pub(crate) fn decide_waiting(&mut self) -> Result<()> {
        let Some(dm) = self.map.as_ref() else { return Ok(()) };
        let last = self.rule.flush(dm.map());
        let headers = std::mem::take(&mut self.awaiting);
        self.publish(&last, &headers)
    }

    /// Writes the links of the decisions made (accepted closures) to the map file, then
    /// publishes each decision (a closure, or a rejected candidate) with its frame's header
    /// stamps (`headers`: those of the frames they may be for, with their loop test's time).
    /// Links the map file refuses are held with the decisions after them ([`crate::held`]):
    /// those are copied and published once the links are written.
    pub(crate) fn publish(
        &mut self,
        found: &[LoopClosure],
        headers: &[(DescriptorHeader, u64)],
    ) -> Result<()> {
        self.held_links.extend(self.rule.take_links());
        // while blocked, links are tried again with the held frame, every held::RETRY
        let written =
            (self.blocked.is_none() || self.held_links.is_empty()) && self.write_held_links()?;
        if !written {
            self.held_decisions.push((found.to_vec(), headers.to_vec()));
            return Ok(());
        }
        self.publish_held()?;
        self.publish_now(found, headers)
    }

    /// Writes the held links, then publishes the decisions held for them, oldest first.
    pub(crate) fn release_decisions(&mut self) -> Result<()> {
        if self.write_held_links()? {
            self.publish_held()?;
        }
        Ok(())
    }

    /// Publishes the decisions held for their links (written by now), oldest first.
    fn publish_held(&mut self) -> Result<()> {
        for (found, headers) in std::mem::take(&mut self.held_decisions) {
            self.publish_now(&found, &headers)?;
        }
        Ok(())
    }

    /// Writes the held links to the map file (the accepted closures' links go there before the
    /// closures are published); returns whether none is held any more. A refusal
    /// ([`MapFileError::NotWritten`]) keeps them held; an invalid link drops them with a warning.
    fn write_held_links(&mut self) -> Result<bool> {
        if self.held_links.is_empty() {
            return Ok(true);
        }
        let Some(dm) = self.map.as_mut() else { return Ok(true) };
        match dm.add_links(&self.held_links) {
            Ok(()) => self.held_links.clear(),
            Err(InsertError::File(e @ MapFileError::NotWritten { .. })) => {
                let n = self.held_links.len();
                let what = format!(
                    "{n} link{} could not be written: the decisions that made them are held, \
                     published once they are",
                    if n == 1 { "" } else { "s" }
                );
                self.refused(&what, &e);
                return Ok(false);
            }
            Err(e @ InsertError::File(_)) => {
                let file = self.cfg.mapper.map_file.display();
                return Err(anyhow!(
                    "map file {file}: writing {} links: {e}",
                    self.held_links.len()
                ));
            }
            Err(e) => {
                let file = self.cfg.mapper.map_file.display();
                warn!("map file {file}: links not stored: {e}");
                self.held_links.clear();
            }
        }
        Ok(true)
    }

    /// Publishes each decision (its links written), recording each frame's end-to-end latency
    /// and its look-ahead wait. A decision with no header is a replayed frame's (a restart's
    /// replay ended before its look-ahead came): it is published only when the frame's
    /// descriptor came again, as a duplicate from the extractor's history (a frame waiting when
    /// the mapper was killed), and not otherwise (the mapper stopped or saw the end of the
    /// stream after it, and decided it then).
    fn publish_now(
        &mut self,
        found: &[LoopClosure],
        headers: &[(DescriptorHeader, u64)],
    ) -> Result<()> {
        let base = self.session.as_ref().map_or(0, |s| s.seq_base);
        let mut any_candidate = false;
        for d in found {
            let Some((h, tested)) = headers.iter().find(|(h, _)| base + h.seq == d.query_seq)
            else {
                // a frame of the replay whose look-ahead came after the restart: published when
                // its descriptor comes again (the extractor's history), else it was before
                debug!(seq = d.query_seq, "replayed frame decided: not sent again, not published");
                continue;
            };
            let c = LoopClosure {
                query_stamp_ns: h.stamp_ns,
                frame_sent_ns: h.frame_sent_ns,
                sent_ns: now_ns(),
                layer: Name::truncated(h.layer.as_str()),
                ..*d
            };
            if c.is_accepted() {
                self.closures_pub.send_copy(c).map_err(|e| anyhow!("closure publish: {e:?}"))?;
                self.closures += 1;
                info!(
                    query = c.query_seq,
                    matched = c.match_seq,
                    cross_session = c.cross_session(),
                    distance = c.distance,
                    confidence = c.confidence,
                    "loop closure"
                );
                self.notify(update_event::CLOSURE);
            } else {
                self.candidates_pub
                    .send_copy(c)
                    .map_err(|e| anyhow!("candidate publish: {e:?}"))?;
                self.candidates += 1;
                any_candidate = true;
                debug!(query = c.query_seq, matched = ?c.matched(), status = c.status_name(), "no loop closure");
            }
            let now = now_ns();
            self.hist.record_ns(Stage::EndToEnd, now.saturating_sub(h.frame_sent_ns));
            self.hist.record_ns(Stage::Lookahead, now.saturating_sub(*tested));
        }
        if any_candidate {
            self.notify(update_event::CANDIDATE);
        }
        Ok(())
    }

    pub(crate) fn notify(&self, id: usize) {
        if let Err(e) = self.updates.notify_with_custom_event_id(EventId::new(id)) {
            warn!("map/updates notify: {e:?}");
        }
    }
}
