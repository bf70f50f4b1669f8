//! psqd-learner (being written in this session).
