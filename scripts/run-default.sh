#!/bin/sh
# The main job on the built-in default: bonecapd fed by its built-in demo
# session (a synthetic walk of the generic Plug-in Gait subject), with a
# subscriber in the foreground printing the bones it streams (every 12th
# frame, so ten lines a second). Ctrl-C stops both; the daemon keeps
# serving other subscribers meanwhile.
set -eu
cd "$(dirname "$0")/.."
cat <<'TXT'
bonecapd --demo: a synthetic walk of configs/models/pig_fullbody.json at 120 Hz
  WebSocket stream   ws://127.0.0.1:8080/stream   (any client; bonecap tail is one)
                     options: ?units=mm&axes=yup-left&format=binary&subjects=..&bones=..&decimate=N
  UDP subscription   udp://127.0.0.1:51002        build/bonecap tail udp://127.0.0.1:51002
  health / metrics   http://127.0.0.1:8080/health  http://127.0.0.1:8080/metrics
  live markers in    UDP 127.0.0.1:51001 (without --demo; try: build/bonecap replay FILE.c3d --to 127.0.0.1:51001)
Streaming below (bonecap tail, every 12th frame); Ctrl-C stops.
TXT
build/bonecapd --demo 2>build/bonecapd.log &
daemon=$!
stop() {
    kill -TERM "$daemon" 2>/dev/null || true
    wait "$daemon" 2>/dev/null || true
    echo "bonecapd stopped (its log: build/bonecapd.log)"
}
trap stop EXIT
trap 'exit 0' INT TERM
# wait until the stream port answers, at most 5 s
i=0
until build/bonecap tail --count 1 --quiet >/dev/null 2>&1; do
    i=$((i + 1))
    if [ "$i" -ge 50 ] || ! kill -0 "$daemon" 2>/dev/null; then
        echo "bonecapd did not start; its log:" >&2
        cat build/bonecapd.log >&2
        exit 1
    fi
    sleep 0.1
done
build/bonecap tail 'ws://127.0.0.1:8080/stream?decimate=12' || true
