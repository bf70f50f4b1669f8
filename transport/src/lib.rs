//! psqd-transport (being written in this session).
