# mbmpc: the two commands of the README, and helpers.
#   make experiment   set up, build, run the cart-pole CEM experiment (thesis Table 4.1)
#   make test         set up, check formatting, lints and docs, build, run the whole test suite
#                     in an isolated network namespace
.PHONY: setup build experiment test lint spy clean

setup:
	@scripts/setup.sh

build: setup
	cargo build --release

experiment: build
	target/release/mbmpc run configs/cartpole-cem.toml

test: setup lint
	cargo build --all-targets
	scripts/netns-run.sh cargo test --offline --all-targets -- --test-threads=2

lint: setup
	cargo fmt --check
	cargo clippy --all-targets -- -D warnings
	RUSTDOCFLAGS="-D warnings" cargo doc --no-deps

spy: setup
	scripts/lcm-spy.sh

clean:
	cargo clean
