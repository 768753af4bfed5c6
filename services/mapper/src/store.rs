//! Storing: each arrived descriptor validated, appended to the map file (or, not a keyframe,
//! only loop-tested), and acknowledged; gaps refused so that ingest rewinds.

use std::borrow::Cow;

use anyhow::{Context, Result, anyhow};
use dejavu_index::{DurableMap, FlushPolicy, InsertError, MapFileError, MapSpec, UNNAMED_SESSION};
use dejavu_protocol::{
    ACK_DUPLICATE, ACK_DURABLE, ACK_GAP, ACK_NOT_STORED, DescriptorHeader, FLAG_END_OF_STREAM,
    MapAck, NO_SEQ, PROTOCOL_VERSION, now_ns, update_event,
};
use dejavu_sequence::KeyframeRule;
use dejavu_telemetry::Stage;
use tracing::{debug, info, info_span, warn};

use crate::held::{Blocked, Place, not_written};
use crate::startup::{
    enter_session, index_options, log_index, new_format, session_last, start_keyframes,
};
use crate::{Mapper, Pending, permanent};

/// Two descriptors of one image computed again (another run, another thread count) differ by
/// rounding; descriptors of two images by far more (L2-normalised: 0.3 to 1.4 on the bundled
/// sequences). A stored seq whose new descriptor is farther than this is another traversal's.
const SAME_FRAME_DISTANCE: f32 = 0.05;

fn distance(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum::<f32>().sqrt()
}

impl Mapper {
    /// The highest seq of this run's session the mapper has decided, in the source's
    /// numbering (what acks carry): the map's last record, or a later frame not stored.
    pub(crate) fn last_seq(&self) -> Option<u64> {
        let stored = session_last(self.map.as_ref()?, self.session.as_ref()?);
        stored.max(self.decided)
    }

    pub(crate) fn send_ack(&self, seq: u64, flags: u32, generation: u32) -> Result<()> {
        let len = self.map.as_ref().map_or(0, |d| d.map().len() as u64);
        let ack = MapAck {
            version: PROTOCOL_VERSION,
            flags,
            seq,
            map_len: len,
            last_seq: self.last_seq().unwrap_or(NO_SEQ),
            generation,
            ..Default::default()
        };
        self.acks_pub.send_copy(ack).map_err(|e| anyhow!("ack publish: {e:?}"))?;
        Ok(())
    }

    pub(crate) fn ack(&self, h: &DescriptorHeader, flags: u32) -> Result<()> {
        self.send_ack(h.seq, flags, h.generation)
    }

    /// Whether every frame the producer sent before `h` is in the map: its predecessor
    /// (`prev_seq`) is at most the map's last seq, or it is the first of a traversal. Seqs
    /// between the two are ones the source skipped. Records are in seq order, so a frame stored
    /// past a missing one would shut that one out for good.
    pub(crate) fn follows_the_map(&self, h: &DescriptorHeader) -> bool {
        h.prev_seq == NO_SEQ || self.last_seq().is_some_and(|l| h.prev_seq <= l)
    }

    /// Refuses `h` (not stored): a frame before it is missing; ingest rewinds on this ack.
    pub(crate) fn refuse_gap(&mut self, h: &DescriptorHeader) -> Result<bool> {
        self.gaps += 1;
        if self.gap_logged != Some(h.generation) {
            self.gap_logged = Some(h.generation);
            warn!(
                seq = h.seq,
                prev_seq = h.prev_seq,
                map_last = ?self.last_seq(),
                "a frame before seq {} is missing (lost in a restart or an overflow): not stored; \
                 asking ingest to send again from the map's end",
                h.seq
            );
        }
        self.ack(h, ACK_GAP)?;
        Ok(true)
    }

    /// Receives the descriptors that have arrived, stores each and acks it (one wake-up for
    /// all), while fewer than `mapper.max_backlog` stored frames wait for their loop test.
    pub(crate) fn store_arrived(
        &mut self,
        sub: &dejavu_protocol::ports::DescriptorSubscriber,
    ) -> Result<()> {
        let mut any = self.retry_held()?;
        while self.blocked.is_none()
            && self.pending.len() < self.cfg.mapper.max_backlog
            && let Some(sample) =
                sub.receive().map_err(|e| anyhow!("descriptors receive: {e:?}"))?
        {
            let recv = now_ns();
            any |= self.on_descriptor(sample.user_header(), sample.payload(), recv)?;
        }
        if any {
            self.notify(update_event::ACK);
        }
        // the approximate index takes the batch's places at once, on every core; each stored
        // frame's index_insert stage is its own insert plus its share of that
        if !self.inserted_ns.is_empty() {
            let t0 = now_ns();
            if let Some(Err(e)) = self.map.as_mut().map(DurableMap::index_appended) {
                warn!("approximate index dropped, the map is searched exactly: {e}");
            }
            let share = now_ns().saturating_sub(t0) / self.inserted_ns.len() as u64;
            for ns in self.inserted_ns.drain(..) {
                self.hist.record_ns(Stage::IndexInsert, ns + share);
            }
        }
        Ok(())
    }

    /// Validates and stores one descriptor and acks it; a stored frame joins `pending` for the
    /// loop test. Returns whether an ack was sent (the caller then wakes the extractor).
    /// An ack promises storage (and the fsync under `every_record`), not the loop test: sent
    /// before the search, acks let the extractor go on while the mapper searches.
    pub(crate) fn on_descriptor(
        &mut self,
        h: &DescriptorHeader,
        payload: &[f32],
        recv: u64,
    ) -> Result<bool> {
        let _span = info_span!("descriptor", seq = h.seq).entered();
        if h.check_version().is_ok() && h.is_end_of_stream() {
            if !self.follows_the_map(h) {
                return self.refuse_gap(h);
            }
            // every frame before the end of the stream is answered before it
            let all = std::mem::take(&mut self.pending);
            self.test_loops(all)?;
            self.decide_waiting()?;
            return self.end_stream(h);
        }
        if h.layer.as_str() != self.cfg.mapper.layer {
            debug!(layer = %h.layer, "not the mapped layer; ignored");
            return Ok(false);
        }
        self.received += 1;
        let expected = self.map.as_ref().map(|d| d.map().dim());
        if let Err(e) = h.validate(
            payload,
            expected
                .or(Some(h.dim as usize).filter(|&d| d <= self.cfg.transport.max_descriptor_dim)),
        ) {
            self.rejected += 1;
            warn!("descriptor rejected: {e}");
            return Ok(false);
        }
        if self.map.is_none() {
            let spec = MapSpec {
                model: h.model.as_str().to_owned(),
                layer: h.layer.as_str().to_owned(),
                dim: payload.len(),
            };
            let (dm, report) = DurableMap::open_indexed(
                &self.cfg.mapper.map_file,
                &spec,
                &new_format(&self.cfg),
                self.cfg.mapper.flush,
                index_options(&self.cfg),
            )
            .with_context(|| format!("map file {}", self.cfg.mapper.map_file.display()))?;
            info!("{report}");
            log_index(&dm);
            let mut dm = dm;
            self.session = Some(enter_session(&mut dm, &self.cfg)?);
            self.keyframes = start_keyframes(&self.cfg, Some(&dm), self.session.as_ref());
            self.model = spec.model;
            self.map = Some(dm);
        }
        let base = self.session.as_ref().map_or(0, |s| s.seq_base);
        let Some(seq) = base.checked_add(h.seq) else {
            self.rejected += 1;
            warn!(seq = h.seq, base, "descriptor rejected: its seq overflows the session's");
            return Ok(false);
        };
        let Some(dm) = self.map.as_mut() else { return Ok(false) };
        if h.model.as_str() != self.model {
            self.rejected += 1;
            warn!(
                seq = h.seq,
                "descriptor rejected: model '{}' but the map holds '{}'", h.model, self.model
            );
            return Ok(false);
        }
        if let Some(stored) = dm.map().get(seq) {
            let d = distance(stored.descriptor, payload);
            if d > SAME_FRAME_DISTANCE {
                return Err(permanent(format!(
                    "map file {} already holds frame {} of session '{}' (seq {seq}) with another image's descriptor (distance {d:.3}): \
                     this source is not the traversal stored in the map under that session, and its frames would all be \
                     dropped as duplicates; give this run a new session (dejavu up --session NAME) or \
                     a new mapper.map_file (or run the same source again to continue the session)",
                    self.cfg.mapper.map_file.display(),
                    h.seq,
                    self.session.as_ref().map_or(UNNAMED_SESSION, |s| s.name.as_str()),
                )));
            }
            debug!(seq = h.seq, "already in the map (replayed); not appended again, tested again");
            self.duplicates += 1;
            self.ack(h, ACK_DUPLICATE | ACK_DURABLE)?;
            self.pending.push(Pending { h: *h, recv, seq, unstored: None });
            return Ok(true);
        }
        let last = dm.map().seq_range().map(|(_, l)| l);
        let keyframes = self.keyframes.rule() != KeyframeRule::Off;
        if keyframes && last.is_some_and(|l| seq < l) {
            // below the map's end and not stored: decided not to be a keyframe before the
            // places after it were stored (or skipped by its source); sent again after a
            // restart. Acknowledged and tested against the map as it stands now.
            debug!(seq = h.seq, "not stored before (not a keyframe); acknowledged again");
            self.duplicates += 1;
            self.ack(h, ACK_NOT_STORED | ACK_DUPLICATE | ACK_DURABLE)?;
            let unstored = Some(payload.to_vec());
            self.pending.push(Pending { h: *h, recv, seq, unstored });
            return Ok(true);
        }
        if last.is_some_and(|l| seq < l) {
            // below the map's end but never stored: the source skipped it when the map was
            // written; records are in seq order, so it cannot be appended now
            self.rejected += 1;
            warn!(
                seq = h.seq,
                "not stored: the map holds later seqs and this one was skipped by its source before"
            );
            return Ok(false);
        }
        if !self.follows_the_map(h) {
            return self.refuse_gap(h);
        }
        // seqs between this frame and the one before it (or the session's end) the source skipped
        let end = last.and_then(|l| l.checked_sub(base)).max(self.decided);
        let after = [h.prev_seq, end.unwrap_or(NO_SEQ)].into_iter().filter(|&s| s != NO_SEQ).max();
        let source_skipped = after.map_or(h.seq, |a| h.seq.saturating_sub(a + 1));
        let durable =
            if self.cfg.mapper.flush == FlushPolicy::EveryRecord { ACK_DURABLE } else { 0 };
        if !self.keyframes.decide(payload).store {
            // too close to the last stored place: loop-tested, acknowledged, not stored (the
            // last place is as durable as a stored frame's ack says)
            if self.decided.is_some_and(|d| h.seq <= d) {
                self.duplicates += 1; // sent again: decided the same way as before
            } else {
                self.skipped += source_skipped;
                self.not_stored += 1;
                self.decided = Some(h.seq);
            }
            self.ack(h, ACK_NOT_STORED | durable)?;
            self.pending.push(Pending { h: *h, recv, seq, unstored: Some(payload.to_vec()) });
            return Ok(true);
        }
        let payload = Cow::Borrowed(payload);
        let place = Place { h: *h, payload, recv, seq, source_skipped, durable };
        self.write_place(place)
    }

    /// Stores a keyframe and acks it; one the map file refuses ([`MapFileError::NotWritten`])
    /// is held ([`crate::held`]). Returns whether an ack was sent.
    fn write_place(&mut self, place: Place<'_>) -> Result<bool> {
        let Some(dm) = self.map.as_mut() else { return Ok(false) };
        let Place { h, seq, .. } = place;
        let t0 = now_ns();
        match dm.insert(seq, h.stamp_ns, &place.payload) {
            Ok(()) => {}
            Err(InsertError::File(e @ MapFileError::NotWritten { .. })) => {
                let what = format!(
                    "frame {} (seq {seq}) could not be written: it is held, not acknowledged",
                    h.seq
                );
                self.refused(&what, &e);
                self.held_place = Some(place.into_owned());
                return Ok(false);
            }
            Err(e @ InsertError::File(_)) => {
                return Err(anyhow!("map file {}: {e}", self.cfg.mapper.map_file.display()));
            }
            Err(e) => {
                self.rejected += 1;
                warn!("descriptor seq {} not stored: {e}", h.seq);
                return Ok(false);
            }
        }
        self.inserted_ns.push(now_ns().saturating_sub(t0));
        // the place as the map holds it (its codes), as a restart reads it back
        if let Some(r) = dm.map().get(seq) {
            self.keyframes.stored(r.descriptor);
        }
        self.skipped += place.source_skipped;
        self.ack(&h, place.durable)?;
        self.pending.push(Pending { h, recv: place.recv, seq, unstored: None });
        Ok(true)
    }

    /// Acknowledges the end of the stream, every frame before it decided and published and the
    /// map synced; held while decisions wait for their links ([`crate::held`]), so that the
    /// run does not end before they are published.
    fn end_stream(&mut self, h: &DescriptorHeader) -> Result<bool> {
        if self.blocked.is_some() {
            self.held_end = Some(*h);
            return Ok(false);
        }
        self.sync_map("map sync at end of stream")?;
        info!(
            seq = h.seq,
            records = self.map.as_ref().map_or(0, |d| d.map().len()),
            "end of stream"
        );
        self.ack(h, FLAG_END_OF_STREAM | ACK_DURABLE)?;
        Ok(true)
    }

    /// A write the map file refused: the block starts, or goes on.
    pub(crate) fn refused(&mut self, what: &str, e: &MapFileError) {
        match self.blocked.as_mut() {
            Some(b) => b.refused_again(what, e),
            None => self.blocked = Some(Blocked::new(what, e)),
        }
    }

    /// Tries what is held again when it is due: the links (and then the decisions that wait
    /// for them), then the frame. Returns whether an ack was sent.
    fn retry_held(&mut self) -> Result<bool> {
        if !self.blocked.as_ref().is_some_and(Blocked::due) {
            return Ok(false);
        }
        if self.held_session {
            self.enter_held_session()?;
        }
        self.release_decisions()?;
        let mut acked = false;
        if self.held_links.is_empty()
            && let Some(place) = self.held_place.take()
        {
            acked = self.write_place(place)?;
        }
        if self.held_place.is_none()
            && self.held_links.is_empty()
            && !self.held_session
            && let Some(b) = self.blocked.take()
        {
            b.ended(&self.cfg.mapper.map_file.display().to_string());
            if let Some(end) = self.held_end.take() {
                acked |= self.end_stream(&end)?;
            }
        }
        Ok(acked)
    }

    /// Writes the entry of the session this run stores its frames in, refused at the start,
    /// and rebuilds the keyframe rule's state for it.
    fn enter_held_session(&mut self) -> Result<()> {
        let Some(dm) = self.map.as_mut() else { return Ok(()) };
        match enter_session(dm, &self.cfg) {
            Ok(s) => {
                self.keyframes = start_keyframes(&self.cfg, Some(dm), Some(&s));
                self.session = Some(s);
                self.held_session = false;
            }
            Err(e) => match not_written(&e) {
                Some(m) => self.refused("the session entry could not be written", m),
                None => return Err(e),
            },
        }
        Ok(())
    }

    /// The mapper stops: what is held is tried once more; what is still refused is reported
    /// (the held frame was never acknowledged: ingest sends it again to the next mapper).
    pub(crate) fn stop_held(&mut self) {
        if self.blocked.is_none() {
            return;
        }
        if let Some(b) = self.blocked.as_mut() {
            b.make_due();
        }
        if let Err(e) = self.retry_held() {
            warn!("writing what was held at stop: {e}");
        }
        if self.blocked.is_some() {
            let decisions: usize = self.held_decisions.iter().map(|(d, _)| d.len()).sum();
            warn!(
                frame_held = self.held_place.is_some(),
                links = self.held_links.len(),
                decisions,
                "stopping with writes to the map file still refused: the held frame is sent \
                 again to the next mapper; the held decisions are not published"
            );
        }
    }

    /// Forces the map's records to stable storage; the approximate index is saved too, and a
    /// failure to save it is a warning (the index file is rebuilt from the map file when it is
    /// missing or stale, docs/MAPFILE.md).
    pub(crate) fn sync_map(&mut self, what: &'static str) -> Result<()> {
        let Some(d) = self.map.as_mut() else { return Ok(()) };
        d.sync_records().context(what)?;
        if let Err(e) = d.save_index() {
            warn!("{what}: the approximate index not saved (rebuilt at the next start): {e}");
        }
        Ok(())
    }
}
