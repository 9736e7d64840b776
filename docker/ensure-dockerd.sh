#!/usr/bin/env bash
# Make a Docker daemon available for tests/test_docker_live.py, when this machine allows it. Never fails:
# it always exits 0, and the test skips (saying why) when no daemon answers afterwards.
#
#   docker/ensure-dockerd.sh          (.ci/run calls it before the test suite)
#
#   - a daemon answers `docker info`: nothing to do
#   - no docker engine and running as root with apt-get: install Debian's docker.io, debootstrap and
#     docker-compose (v1), bounded by ENSURE_DOCKERD_APT_TIMEOUT_S (default 600 s)
#   - dockerd installed but not running: start it in the background (log: ENSURE_DOCKERD_LOG, default
#     /tmp/dockerd.log) and wait up to ENSURE_DOCKERD_WAIT_S (default 60 s) for `docker info`
#   - not root, or none of that works: say so on stderr, exit 0
set -u

APT_LIMIT=${ENSURE_DOCKERD_APT_TIMEOUT_S:-600}
WAIT=${ENSURE_DOCKERD_WAIT_S:-60}
LOG=${ENSURE_DOCKERD_LOG:-/tmp/dockerd.log}

say() { printf '[ensure-dockerd] %s\n' "$*" >&2; }
answers() { command -v docker >/dev/null 2>&1 && timeout 20 docker info >/dev/null 2>&1; }

if answers; then
    exit 0
fi
root=0; [[ $(id -u) == 0 ]] && root=1

if ! command -v dockerd >/dev/null 2>&1; then
    if [[ $root == 1 ]] && command -v apt-get >/dev/null 2>&1; then
        say "installing docker.io debootstrap docker-compose (apt-get, at most ${APT_LIMIT} s)"
        export DEBIAN_FRONTEND=noninteractive
        t0=$(date +%s)
        if timeout "$APT_LIMIT" apt-get update -qq >/dev/null 2>&1 \
            && timeout $(( APT_LIMIT - ($(date +%s) - t0) + 1 )) apt-get install -y -qq --no-install-recommends \
                docker.io debootstrap docker-compose >/dev/null 2>&1; then
            say "installed in $(( $(date +%s) - t0 )) s"
        else
            say "apt-get could not install docker.io; the container tests will skip"
            exit 0
        fi
    else
        exit 0   # no engine, and no way to install one here: the container tests skip
    fi
fi

if answers; then   # the package's own service may have started it
    exit 0
fi
if [[ $root != 1 ]]; then
    say "dockerd is installed but not running, and starting it needs root; the container tests will skip"
    exit 0
fi
say "starting dockerd (log: $LOG)"
# setsid + nohup: the daemon outlives this script and the CI step that ran it
setsid nohup dockerd >"$LOG" 2>&1 < /dev/null &
pid=$!
for _ in $(seq "$WAIT"); do
    if answers; then
        say "dockerd (pid $pid) answers"
        exit 0
    fi
    if ! kill -0 "$pid" 2>/dev/null; then
        say "dockerd exited; last lines of $LOG:"
        tail -n 5 "$LOG" >&2
        exit 0
    fi
    sleep 1
done
say "dockerd did not answer within ${WAIT} s (see $LOG); the container tests will skip"
exit 0
