//! psqd's end-to-end tests live in the one integration-test binary `tests/e2e/` (a module per
//! scenario, so that the suite links once); this library is intentionally empty.
