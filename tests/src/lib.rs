//! psqd-tests (being written in this session).
