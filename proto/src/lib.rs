//! psqd-proto (being written in this session).
