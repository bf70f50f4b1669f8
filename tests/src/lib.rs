//! psqd's end-to-end tests live in the integration-test binary `tests/e2e/` (a module per
//! scenario, so that the suite links once), and the deployment files' checks in `tests/deploy.rs`;
//! this library is intentionally empty.
