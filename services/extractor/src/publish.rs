//! One descriptor message: a layer's values with the frame's stage stamps.

use anyhow::{Result, anyhow};
use dejavu_protocol::ports::DescriptorPublisher;
use dejavu_protocol::{DescriptorHeader, FrameHeader, Name, now_ns};

/// What the extractor measured for one frame.
pub(crate) struct Stamps {
    pub(crate) idle: u64,
    pub(crate) recv: u64,
    pub(crate) preprocess_ns: u64,
    pub(crate) forward_ns: u64,
    pub(crate) prev_publish_ns: u64,
}

#[allow(clippy::too_many_arguments)]
pub(crate) fn publish(
    publisher: &DescriptorPublisher,
    d: &dejavu_engine::Descriptors,
    row: Option<&[f32]>,
    h: &FrameHeader,
    index: usize,
    count: usize,
    model: Name,
    layer: Name,
    st: &Stamps,
) -> Result<u64> {
    let Some(row) = row else { return Err(anyhow!("layer {}: empty descriptor", d.layer)) };
    let mut s = publisher
        .loan_slice_uninit(row.len())
        .map_err(|e| anyhow!("loan {} f32 for layer {}: {e:?}", row.len(), d.layer))?;
    *s.user_header_mut() = DescriptorHeader {
        stamp_ns: h.stamp_ns,
        model,
        layer,
        dim: row.len() as u32,
        layer_index: index as u16,
        layer_count: count as u16,
        decode_ns: h.decode_ns,
        frame_publish_ns: h.prev_publish_ns,
        frame_sent_ns: h.sent_ns,
        extractor_idle_ns: st.idle,
        frame_received_ns: st.recv,
        preprocess_ns: st.preprocess_ns,
        forward_ns: st.forward_ns,
        prev_publish_ns: st.prev_publish_ns,
        prev_seq: h.prev_seq,
        generation: h.generation,
        ..DescriptorHeader::new(h.seq)
    };
    let mut s = s.write_from_slice(row); // loaned with row.len() values: the lengths match
    let t = now_ns();
    s.user_header_mut().sent_ns = t;
    s.send().map_err(|e| anyhow!("send descriptor {}: {e:?}", h.seq))?;
    Ok(now_ns() - t)
}
