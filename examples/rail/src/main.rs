//! `rail-env`: serves the rail environment to psqd (`examples/rail.toml`). psqd starts it with
//! `--listen 127.0.0.1:0 --num-envs N` and reads its address from stdout.

fn main() {
    psqd_actors::env::served::server::main(|| Box::new(psqd_example_rail::Rail::new()))
}
