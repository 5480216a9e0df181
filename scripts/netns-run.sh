#!/usr/bin/env bash
# Runs a command inside a fresh network namespace whose only interface is a loopback with
# multicast on and a 224.0.0.0/4 route, so LCM udpm traffic (tests, experiments) can
# neither leave this machine nor meet another run's traffic.
#
#   scripts/netns-run.sh cargo test            # e.g. the test suite
#   scripts/netns-run.sh bash                  # an isolated shell
#
# Nothing inside can reach the network: build and fetch dependencies first
# (`cargo build --all-targets`, `cargo fetch`). Needs root, or unprivileged user
# namespaces (then the command runs as a mapped root user). Inside, MBMPC_NETNS=1 is set;
# called again from inside, the script just runs the command.
set -euo pipefail

if [ $# -eq 0 ]; then
  echo "usage: $0 COMMAND [ARGS...]" >&2
  exit 2
fi
if [ "${MBMPC_NETNS:-}" = 1 ]; then
  exec "$@"
fi

# Inside the namespace: bring up loopback with multicast and route multicast to it.
setup='
set -e
PATH="$PATH:/usr/sbin:/sbin"
ip link set lo up
ip link set lo multicast on
ip route add 224.0.0.0/4 dev lo
export MBMPC_NETNS=1
exec "$@"
'
if [ "$(id -u)" -eq 0 ]; then
  exec unshare --net -- bash -c "$setup" netns-run "$@"
else
  exec unshare --user --map-root-user --net -- bash -c "$setup" netns-run "$@"
fi
