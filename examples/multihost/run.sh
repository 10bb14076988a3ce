#!/usr/bin/env bash
# Scale-out by hand on one Linux machine (as root): a learner "host" and two actor "hosts" in
# their own network namespaces joined by veth links (10.213.k.1 learner side, 10.213.k.2 actor k),
# each with its own iceoryx2 prefix, so zenoh is the only path between them. Runs for
# ${SECONDS_TO_RUN:-40} s, prints what reached the learner per actor and what the actors applied,
# then the measured figures of `diver bench scale-out --json`.
#   cargo build --release && examples/multihost/run.sh target/release/diver
set -euo pipefail
diver=$(realpath "${1:-target/release/diver}")
cd "$(dirname "$0")/../.."
export DIVER_DATA=${DIVER_DATA:-$(realpath ../shared/data)}
run_for=${SECONDS_TO_RUN:-40}
tag=dvx$$
work=$(mktemp -d)
pids=()
cleanup() {
  for p in "${pids[@]}"; do kill "$p" 2>/dev/null || true; done
  wait 2>/dev/null || true
  for ns in "${tag}l" "${tag}a1" "${tag}a2"; do ip netns del "$ns" 2>/dev/null || true; done
  rm -rf "$work"
}
trap cleanup EXIT INT TERM

examples/multihost/make-credentials.sh "$work" >/dev/null
ip netns add "${tag}l"; ip -n "${tag}l" link set lo up
for k in 1 2; do
  ns=${tag}a$k
  ip netns add "$ns"; ip -n "$ns" link set lo up
  ip link add "${tag}${k}l" type veth peer name "${tag}${k}a"
  ip link set "${tag}${k}l" netns "${tag}l"; ip link set "${tag}${k}a" netns "$ns"
  ip -n "${tag}l" addr add "10.213.$k.1/30" dev "${tag}${k}l"; ip -n "${tag}l" link set "${tag}${k}l" up
  ip -n "$ns" addr add "10.213.$k.2/30" dev "${tag}${k}a"; ip -n "$ns" link set "${tag}${k}a" up
done

in_ns() { # NS PREFIX LOG ARGS...
  local ns=$1 prefix=$2 log=$3; shift 3
  DIVER_IPC_PREFIX=$prefix RAYON_NUM_THREADS=1 RUST_LOG=info ip netns exec "$ns" "$diver" "$@" \
    >"$work/$log.log" 2>&1 &
  pids+=($!)
}
wait_log() { # LOG NEEDLE
  for _ in $(seq 600); do grep -q "$2" "$work/$1.log" 2>/dev/null && return 0; sleep 0.1; done
  echo "no '$2' in $1.log"; cat "$work/$1.log"; exit 1
}

lp=dvx_${tag}_l_
in_ns "${tag}l" "$lp" recorder recorder --session-dir "$work/s"
wait_log recorder recording
in_ns "${tag}l" "$lp" rewarder rewarder --init-weights models/padg-il.safetensors \
  --publish-every 2 --session-dir "$work/s"
wait_log rewarder "rewarder ready"
in_ns "${tag}l" "$lp" ingress ingress --session demo --listen tcp/0.0.0.0:7450 \
  --zenoh-config "$work/learner.json5" --report-every-s 2
wait_log ingress "ingress ready"
for k in 1 2; do
  ap=dvx_${tag}_a${k}_
  in_ns "${tag}a$k" "$ap" "planner$k" planner --stochastic --seed "$k" \
    --checkpoint models/padg-il.safetensors
  wait_log "planner$k" "planner ready"
  in_ns "${tag}a$k" "$ap" "actor$k" actor --session demo --connect "tcp/10.213.$k.1:7450" \
    --actor-id "$k" --zenoh-config "$work/actor.json5"
  wait_log "actor$k" "actor ready"
  in_ns "${tag}a$k" "$ap" "perception$k" perception --worlds 2 --scenario all --seed "$k" --rate 10
done
echo "running for $run_for s ..."
sleep "$run_for"
echo
echo "== learner: ingress (per actor: rollouts republished, staleness in versions) =="
grep "ingress stats" "$work/ingress.log" | tail -1 | sed 's/.*stats=//' | python3 -c '
import json, sys
s = json.load(sys.stdin)
print("rollouts %d  rejected %d  stale dropped %d  latest weights v%d"
      % (s["rollouts"], s["rejected"], s["stale_dropped"], s["latest_weights"]))
for a, v in s["actors"].items():
    print("  actor %s: %d rollouts, %.0f B/rollout, staleness last %d max %d mean %.2f"
          % (a, v["rollouts"], v["bytes"] / max(1, v["rollouts"]), v["staleness_last"],
             v["staleness_max"], v["staleness_mean"]))'
echo "== learner: GRPO updates on them: $(grep -c 'diver_rewarder::process: update ' "$work/rewarder.log")"
for k in 1 2; do
  echo "== actor $k: weights applied: $(grep -o 'weights v[0-9]* applied' "$work/planner$k.log" | tail -1) ($(grep -c ' applied' "$work/planner$k.log") swaps)"
done
echo
echo "== diver bench scale-out --json =="
"$diver" bench scale-out --json | python3 -m json.tool
