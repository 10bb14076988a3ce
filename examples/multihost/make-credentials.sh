#!/usr/bin/env bash
# Makes the scale-out credentials: DIR/credentials.txt (the learner's user:password
# dictionary), DIR/learner.json5 and DIR/actor.json5 (the shipped configs with a fresh random
# password). Copy learner.json5 + credentials.txt to the learner host, actor.json5 to each
# actor host; all three are chmod 600.
#   examples/multihost/make-credentials.sh /etc/diver
set -euo pipefail
dir=${1:?usage: make-credentials.sh DIR}
here=$(cd "$(dirname "$0")" && pwd)
mkdir -p "$dir"
umask 077
pw=$(head -c 24 /dev/urandom | base64 | tr -d '/+=' | head -c 32)
printf 'actor:%s\n' "$pw" > "$dir/credentials.txt"
sed "s#\"credentials.txt\"#\"$dir/credentials.txt\"#" "$here/learner.json5" > "$dir/learner.json5"
sed "s#\"CHANGE-ME\"#\"$pw\"#" "$here/actor.json5" > "$dir/actor.json5"
echo "wrote $dir/credentials.txt, $dir/learner.json5, $dir/actor.json5"
