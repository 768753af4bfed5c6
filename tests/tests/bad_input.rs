//! Bad input to the running services: refused with a log line / error reply, services keep
//! running; a corrupt map file stops the mapper at start and is left untouched; a CPU layout the
//! machine cannot give is refused before any service starts.

use std::time::Duration;

use dejavu_client::{Client, ClientError};
use dejavu_protocol::{DescriptorHeader, FrameHeader, Name, Ports, status};
use dejavu_tests::{TestPipeline, signal};

#[test]
fn bad_frames_descriptors_and_queries_are_refused_and_services_keep_running() {
    // a never-ending slow source keeps the pipeline up while we inject
    let p = TestPipeline::new("bad", "fps = 5.0\nloop = true", 0.68, 30);
    let cfg = p.load_config();
    let client = Client::connect(&cfg.endpoint(), &format!("{}-client", p.prefix))
        .expect("the client connects");
    let mut up = p.up();
    // wait until the mapper has stored a few frames
    let mut stored = 0;
    for _ in 0..600 {
        if let Ok(r) = client.stats(Duration::from_millis(500)) {
            stored = r.stats.frames;
            if stored >= 3 {
                break;
            }
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    assert!(stored >= 3, "pipeline stored frames");
    let ports =
        Ports::new(&cfg.endpoint(), &format!("{}-injector", p.prefix)).expect("the ports open");
    // frames: unknown pixel format, impossible size
    let fpub = ports.frame_publisher().expect("the frame publisher opens");
    let fready = ports.notifier(&ports.names.frames_ready()).expect("the notifier opens");
    for (fmt, w, h) in [(7u32, 4u32, 4u32), (1, 1_000_000, 1_000_000)] {
        let mut s = fpub.loan_slice_uninit(48).expect("a sample is loaned");
        *s.user_header_mut() =
            FrameHeader { width: w, height: h, pixel_format: fmt, ..FrameHeader::new(9_000_000) };
        s.write_from_fn(|_| 0u8).send().expect("the sample is sent");
        fready.notify().expect("the event is sent");
    }
    // descriptors: wrong dim, NaN
    let dpub = ports.descriptor_publisher().expect("the descriptor publisher opens");
    let dready = ports.notifier(&ports.names.descriptors_ready()).expect("the notifier opens");
    let dim =
        client.stats(Duration::from_secs(5)).expect("the mapper answers stats").stats.dim as usize;
    let before =
        client.stats(Duration::from_secs(5)).expect("the mapper answers stats").stats.rejected;
    for (n, nan) in [(dim + 1, false), (dim, true)] {
        let mut s = dpub.loan_slice_uninit(n).expect("a sample is loaned");
        *s.user_header_mut() = DescriptorHeader {
            dim: n as u32,
            layer: Name::new("pool5").unwrap_or_default(),
            model: Name::new("squeezenet").unwrap_or_default(),
            ..DescriptorHeader::new(9_000_000)
        };
        s.write_from_fn(|i| if nan && i == 3 { f32::NAN } else { 0.01 })
            .send()
            .expect("the sample is sent");
        dready.notify().expect("the event is sent");
    }
    // queries: unknown seq, wrong dim, NaN
    match client.query_seq(123_456_789, 5, Duration::from_secs(5)) {
        Err(ClientError::Refused { status: s, message }) => {
            assert_eq!(s, status::UNKNOWN_SEQ, "{message}");
            assert!(message.contains("123456789"), "{message}");
        }
        other => panic!("unknown seq answered {other:?}"),
    }
    match client.query_descriptor(&[0.5; 7], 3, Duration::from_secs(5)) {
        Err(ClientError::Refused { status: s, .. }) => assert_eq!(s, status::WRONG_DIM),
        other => panic!("wrong-dim query answered {other:?}"),
    }
    // still running: a good query works and the bad descriptors were counted
    std::thread::sleep(Duration::from_millis(500));
    let r = client.stats(Duration::from_secs(5)).expect("the mapper still answers");
    assert_eq!(r.stats.rejected, before + 2, "wrong dim and NaN descriptors rejected");
    let first = r.stats.first_seq;
    let q = client.query_seq(first, 2, Duration::from_secs(5));
    assert!(q.is_ok() || matches!(q, Err(ClientError::Refused { .. })), "{q:?}");
    let later =
        client.stats(Duration::from_secs(5)).expect("the mapper answers stats").stats.frames;
    std::thread::sleep(Duration::from_secs(2));
    let later2 =
        client.stats(Duration::from_secs(5)).expect("the mapper answers stats").stats.frames;
    assert!(
        later2 > later,
        "extractor and ingest keep feeding the map after bad frames ({later} -> {later2})"
    );
    signal(up.id() as i32, libc::SIGTERM);
    let st = up.wait().expect("the child is waited for");
    assert!(st.success(), "clean shutdown on SIGTERM: {st}");
    drop(client);
    p.cleanup();
}

#[test]
fn corrupt_map_file_stops_the_mapper_and_is_left_untouched() {
    let p = TestPipeline::new("corrupt", "", 0.68, 30);
    let garbage: Vec<u8> = (0..5000u32).map(|i| (i * 7 % 251) as u8).collect();
    std::fs::write(&p.map_file, &garbage).expect("the map file is written");
    let (st, err) = p.up_to_end();
    assert!(!st.success(), "dejavu up must fail on a corrupt map file");
    assert!(err.contains(&p.map_file.display().to_string()), "error names the map file:\n{err}");
    assert_eq!(std::fs::read(&p.map_file).unwrap_or_default(), garbage, "map file left untouched");
    p.cleanup();
}

#[test]
fn a_cpu_layout_this_machine_cannot_give_is_refused_before_any_service_starts() {
    let allowed = dejavu_sched::current_affinity().expect("this thread's CPU affinity reads");
    let Some(absent) = (0..1024).find(|c| !allowed.contains(c)) else {
        panic!("every CPU allowed")
    };
    let p = TestPipeline::new("bad-cpu", &format!("[cpu]\nmapper = [{absent}]"), 0.68, 30);
    let (st, err) = p.up_to_end();
    assert!(!st.success(), "dejavu up must refuse the layout");
    assert!(
        err.contains("cpu.mapper")
            && err.contains(&format!("[{absent}]"))
            && err.contains(&p.config.display().to_string()),
        "the error names the config, the key and the CPU:\n{err}"
    );
    assert!(!err.contains("dejavu-mapper"), "no service was started:\n{err}");
    assert!(!p.map_file.exists(), "no map file was created");
    p.cleanup();
}
