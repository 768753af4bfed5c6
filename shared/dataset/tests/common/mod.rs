//! Helpers shared by the evaluation's test binaries.

/// A requirement of the calling test that is missing here (data under `../shared`, a GPU
/// adapter): under `DEJAVU_REQUIRE_DATA=1` (CI, which has both) the test fails naming it;
/// otherwise this prints a `SKIP:` line and the caller returns.
pub fn missing(what: &str) {
    if std::env::var("DEJAVU_REQUIRE_DATA").as_deref() == Ok("1") {
        panic!("DEJAVU_REQUIRE_DATA=1 and this test's requirement is missing: {what}");
    }
    println!("SKIP: {what} (DEJAVU_REQUIRE_DATA=1 makes this a failure)");
}
