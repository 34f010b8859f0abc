#!/usr/bin/env bash
# The simulator and a controller on two network namespaces joined by a veth pair, connected by
# explicit endpoints (no loopback, no scouting): what running them on two hosts looks like.
# Usage: netns.sh QLOOP_BINARY. Exit 77 when namespaces cannot be made here (not root, no `ip`).
# Sets up and tears down everything it creates.
set -euo pipefail
QLOOP=${1:?usage: netns.sh QLOOP_BINARY}
if [[ $(id -u) -ne 0 ]] || ! command -v ip >/dev/null; then
  echo "skipped: needs root and iproute2 (ip netns)"; exit 77
fi
A=qloop-a-$$ B=qloop-b-$$ VA=qla$$ VB=qlb$$
cleanup() {
  ip netns del "$A" 2>/dev/null || true
  ip netns del "$B" 2>/dev/null || true
}
trap cleanup EXIT
if ! ip netns add "$A" 2>/dev/null; then
  echo "skipped: cannot create network namespaces here"; exit 77
fi
ip netns add "$B"
ip link add "$VA" type veth peer name "$VB"
ip link set "$VA" netns "$A"
ip link set "$VB" netns "$B"
ip -n "$A" addr add 10.77.0.1/24 dev "$VA"
ip -n "$B" addr add 10.77.0.2/24 dev "$VB"
for ns in "$A" "$B"; do ip -n "$ns" link set lo up; done
ip -n "$A" link set "$VA" up
ip -n "$B" link set "$VB" up
# Host A cannot reach host B's loopback: only the veth link joins them.
out=$(mktemp)
RUST_LOG=warn ip netns exec "$A" "$QLOOP" sim --listen tcp/10.77.0.1:7447 --run hosts \
  --episodes 2 --steps 40 --json >"$out" &
sim=$!
RUST_LOG=warn timeout 60 ip netns exec "$B" "$QLOOP" control --connect tcp/10.77.0.1:7447 \
  --run hosts --policy paqs --episodes 2 >/dev/null
wait "$sim"
cat "$out"
rm -f "$out"
