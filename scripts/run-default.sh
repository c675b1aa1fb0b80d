#!/bin/sh
# The main job on the built-in default: bonecapd fed by its built-in demo
# session (a synthetic walk of the generic Plug-in Gait subject), streaming
# bone transforms until Ctrl-C.
set -eu
cd "$(dirname "$0")/.."
cat <<'TXT'
bonecapd --demo: a synthetic walk of configs/models/pig_fullbody.json at 120 Hz
  WebSocket stream   ws://127.0.0.1:8080/stream   watch it: build/bonecap tail
                     options: ?units=mm&axes=yup-left&format=binary&subjects=..&bones=..&decimate=N
  UDP subscription   udp://127.0.0.1:51002        watch it: build/bonecap tail udp://127.0.0.1:51002
  health / metrics   http://127.0.0.1:8080/health  http://127.0.0.1:8080/metrics
  live markers in    UDP 127.0.0.1:51001 (without --demo; try: build/bonecap replay FILE.c3d --to 127.0.0.1:51001)
Ctrl-C stops it.
TXT
exec build/bonecapd --demo
