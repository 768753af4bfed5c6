//! A write the OS refuses (here the process's file-size limit, `RLIMIT_FSIZE`, which fails a
//! write past it as a full disk fails it) is undone: the insert is `NotWritten`, the file
//! still ends at its last record, and the same record is written once the limit is lifted.
//! Its own test binary: the limit is the whole process's.

use std::path::Path;

mod common;

use common::{desc, spec};
use dejavu_index::{DurableMap, FlushPolicy, InsertError, MapFileError, record_len};

fn set_file_size_limit(bytes: libc::rlim_t) {
    let mut lim = libc::rlimit { rlim_cur: 0, rlim_max: 0 };
    // SAFETY: getrlimit/setrlimit on this process with a valid pointer.
    unsafe {
        assert_eq!(libc::getrlimit(libc::RLIMIT_FSIZE, &mut lim), 0, "getrlimit");
        lim.rlim_cur = bytes.min(lim.rlim_max);
        assert_eq!(libc::setrlimit(libc::RLIMIT_FSIZE, &lim), 0, "setrlimit");
    }
}

fn len(path: &Path) -> u64 {
    std::fs::metadata(path).expect("stat").len()
}

#[test]
fn a_refused_write_is_undone_and_the_same_record_is_written_later() {
    // a write past the limit fails with EFBIG instead of killing the process
    // SAFETY: setting a signal's disposition to ignore.
    unsafe { libc::signal(libc::SIGXFSZ, libc::SIG_IGN) };
    let dim = 300;
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("map.djv");
    let (mut m, _) = DurableMap::open(&path, &spec(dim), FlushPolicy::EveryRecord).expect("open");
    for s in 0..5 {
        m.insert(s, s, &desc(s, dim)).expect("insert");
    }
    let end = len(&path);
    // room for half a record: the write starts, and fails part way
    set_file_size_limit(end + record_len(dim) as u64 / 2);
    for _ in 0..3 {
        match m.insert(5, 5, &desc(5, dim)) {
            Err(InsertError::File(MapFileError::NotWritten { path: p, op, source })) => {
                assert_eq!(p, path);
                assert_eq!(op, "append record");
                assert_eq!(source.raw_os_error(), Some(libc::EFBIG), "{source}");
            }
            other => panic!("expected NotWritten, got {other:?}"),
        }
        assert_eq!(len(&path), end, "the partial record is cut off");
        assert_eq!(m.map().len(), 5);
    }
    set_file_size_limit(libc::RLIM_INFINITY);
    m.insert(5, 5, &desc(5, dim)).expect("the same record, once the limit is lifted");
    m.insert(6, 6, &desc(6, dim)).expect("and the next");
    drop(m);
    let (reopened, report) =
        DurableMap::open(&path, &spec(dim), FlushPolicy::EveryRecord).expect("reopen");
    assert_eq!(report.torn_tail, None);
    assert_eq!(reopened.map().len(), 7);
    for s in 0..7 {
        let r = reopened.map().get(s).expect("every record");
        assert_eq!(r.descriptor, &desc(s, dim)[..]);
    }
}
