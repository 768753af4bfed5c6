//! `include/dejavu.h` is the header cbindgen generates from this crate (build.rs writes it to
//! `OUT_DIR`): C and C++ users read the checked-in copy, so it must never drift from the code.
//! `DEJAVU_BLESS=1 cargo test -p dejavu-c --test header` rewrites it.

use std::path::Path;

const GENERATED: &str = include_str!(concat!(env!("OUT_DIR"), "/dejavu.h"));

#[test]
fn checked_in_header_is_the_generated_one() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("include/dejavu.h");
    if std::env::var("DEJAVU_BLESS").as_deref() == Ok("1") {
        std::fs::write(&path, GENERATED).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    }
    let checked_in = std::fs::read_to_string(&path)
        .unwrap_or_else(|e| panic!("{}: {e} (generate it with DEJAVU_BLESS=1)", path.display()));
    assert!(
        checked_in == GENERATED,
        "{} differs from what cbindgen generates from clients/c/src: run \
         `DEJAVU_BLESS=1 cargo test -p dejavu-c --test header` and commit the header",
        path.display()
    );
}

#[test]
fn every_function_is_documented() {
    // a declaration is documented when the line before its first line is a comment
    let lines: Vec<&str> = GENERATED.lines().collect();
    for (i, l) in lines.iter().enumerate() {
        let starts_fn = l.contains(" dejavu_") && l.contains('(') && !l.starts_with("//");
        let starts_decl = !l.starts_with(' ') && !l.starts_with('#');
        if starts_fn && starts_decl {
            let before = i.checked_sub(1).and_then(|j| lines.get(j)).copied().unwrap_or("");
            assert!(before.starts_with("//"), "undocumented in dejavu.h: {l}");
        }
    }
    assert!(GENERATED.contains("int dejavu_query_descriptor("), "{GENERATED}");
}
