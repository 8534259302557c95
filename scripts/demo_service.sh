#!/usr/bin/env bash
# The service half of `make demo`: the embedded job service (`aligner serve`: API, dashboard, a
# compute and a gateway worker; SQLite, no server to install) and a mocked ABB controller (FTP)
# on free loopback ports, the controller registered, keys created, one job submitted over HTTP
# with the client (`aligner jobs`), followed to its end; then where its RAPID module landed and
# the dashboard to look at it. Everything started here is stopped on the way out, whatever
# happens (Ctrl-C too).
#   scripts/demo_service.sh MODEL CURVE [OUT]    (OUT default out/demo/service, emptied first)
# Interactive: waits for Enter before stopping, so the dashboard can be opened; DEMO_HOLD=0
# stops at once. BIN: where `aligner` and `python` are (default .venv/bin).
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
bin="${BIN:-$root/.venv/bin}"
model="${1:?usage: demo_service.sh MODEL CURVE [OUT]}"
curve="${2:?usage: demo_service.sh MODEL CURVE [OUT]}"
out="${3:-$root/out/demo/service}"
aligner="$bin/aligner"
python="$bin/python"
controller=demo-cell

free_port() { "$python" -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'; }
wait_until() {  # wait_until SECONDS WHAT COMMAND...: until COMMAND succeeds
  local deadline=$((SECONDS + $1)) what="$2"; shift 2
  until "$@" >/dev/null 2>&1; do
    if ((SECONDS >= deadline)); then echo "demo: $what did not come up (logs in $out)" >&2; return 1; fi
    sleep 0.5
  done
}
port_open() { "$python" -c 'import socket, sys; socket.create_connection(("127.0.0.1", int(sys.argv[1])), timeout=1)' "$1"; }
ready() { "$python" -c 'import sys, urllib.request; urllib.request.urlopen(sys.argv[1] + "/readyz", timeout=2)' "$1"; }

rm -rf "$out"
mkdir -p "$out"
data="$out/data"
home="$out/controller"
serve_pid="" mock_pid=""
stop() {
  local code=$?
  set +e
  trap - EXIT INT TERM
  # SIGTERM: serve stops its workers, the mocked controller closes its servers.
  for pid in $serve_pid $mock_pid; do
    kill -TERM "$pid" 2>/dev/null && wait "$pid" 2>/dev/null
  done
  echo "demo: service and mocked controller stopped (state and logs in ${out#"$root"/})"
  exit "$code"
}
trap stop EXIT
trap 'exit 130' INT TERM

# The robot's credentials reach the gateway through the environment, never the database.
export ALIGNER_ROBOT_USER="demo" ALIGNER_ROBOT_PASSWORD
ALIGNER_ROBOT_PASSWORD="$("$python" -c 'import secrets; print(secrets.token_urlsafe(12))')"
ftp_port="$(free_port)"
"$aligner" mock-controller --protocols ftp --base-port "$ftp_port" --home "$home" \
  --username "$ALIGNER_ROBOT_USER" --password-env ALIGNER_ROBOT_PASSWORD >"$out/mock-controller.log" 2>&1 &
mock_pid=$!
wait_until 30 "the mocked controller" port_open "$ftp_port"

"$aligner" migrate --data-dir "$data" >/dev/null
"$aligner" controllers add "$controller" --protocol ftp --host 127.0.0.1 --port "$ftp_port" \
  --remote-dir /trim --username-env ALIGNER_ROBOT_USER --password-env ALIGNER_ROBOT_PASSWORD \
  --data-dir "$data" >/dev/null
mes_key="$("$aligner" keys create --role mes --name demo-mes --data-dir "$data" 2>/dev/null)"
operator_key="$("$aligner" keys create --role operator --name demo-operator --data-dir "$data" 2>/dev/null)"

port="$(free_port)"
url="http://127.0.0.1:$port"
"$aligner" serve --port "$port" --data-dir "$data" >"$out/serve.log" 2>&1 &
serve_pid=$!
wait_until 120 "aligner serve" ready "$url"
echo "demo: service on $url, mocked ABB controller $controller on ftp://127.0.0.1:$ftp_port"

# The MES's part: one submission over HTTP, followed until the job settles.
set +e
job_id="$("$aligner" jobs submit "$model" "$curve" --url "$url" --key "$mes_key" \
  --order-id DEMO-ORDER-1 --case-id DEMO-CASE-1 --arch upper --stage 1 \
  --controller "$controller")"
"$aligner" jobs wait "$job_id" --url "$url" --key "$mes_key" --timeout 600 >/dev/null
rc=$?
set -e
# The job's state and the path of its module on the controller (the upload that succeeded).
read -r state remote < <("$aligner" jobs show "$job_id" --json --url "$url" --key "$mes_key" |
  "$python" -c 'import json, sys; job = json.load(sys.stdin)
print(job["state"], next((u["remote_path"] for u in job["uploads"] if u["result"] == "ok"), ""))')
echo "demo: job $job_id is $state"
if [ -n "$remote" ]; then
  echo "demo: module on controller $controller at $remote (the mocked controller's disk: ${home#"$root"/}$remote)"
else
  echo "demo: no module reached controller $controller (see ${out#"$root"/}/serve.log)"
fi
echo "demo: dashboard $url/dashboard/jobs/$job_id (sign in with the operator key $operator_key)"
if [ -t 0 ] && [ "${DEMO_HOLD:-1}" != 0 ]; then
  read -r -p "demo: press Enter to stop the service " _ || true
fi
exit "$rc"
