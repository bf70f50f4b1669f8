//! psqd end-to-end tests: one binary, one module per scenario.

mod obstacle_pretrain;
