#!/usr/bin/env bash
# Container smoke test: build the CPU image without a registry, run it, check it; then the compose file.
#
#   docker/smoke.sh                 CPU image + container checks + compose (replicas behind nginx)
#   docker/smoke.sh --no-compose    CPU image + container checks only
#   docker/smoke.sh --cuda-build    docker/Dockerfile.cuda: build (its build-time check runs on the CPU), then
#                                   without a GPU: the default (cuda) start exits 3, and with
#                                   SCALABLEMAP_DEVICE=cpu the container checks of step 4 pass
#
# Needs: root or docker access, a running daemon, python3 (standard library), and for compose
# `docker compose` or docker-compose (v1). Reaches only deb.debian.org (the local base), the Python package
# index and 127.0.0.1; builds use the host network so that they can fetch wheels from a loopback server.
#
# Steps (each bounded in time; a failed check stops the script with exit 1; every container, compose project
# and server it started is removed on exit, also on failure):
#   1. base image: docker/local-base.sh (debootstrap + docker import) unless SMOKE_BASE_IMAGE names another
#   2. CPU image: docker/Dockerfile.cpu with BASE_IMAGE = the base, torch from a local wheel folder served on
#      127.0.0.1 (TORCH_FIND_LINKS) and its dependencies from TORCH_INDEX; the build runs its own serving check
#   3. a synthetic six-camera sample: `scalablemap synth` inside the image
#   4. the container (read-only root, no capabilities): Docker's HEALTHCHECK reaches healthy, /v1/predict
#      answers the sample with features, PID 1 runs as uid 1000, `docker stop` (SIGTERM) under load: every
#      admitted request is answered and the container exits 0 within the grace period
#   5. compose: SMOKE_REPLICAS replicas behind nginx on 127.0.0.1; predictions reach more than one replica
#      (each request id answered exactly once, in one replica's access log); `stop` exits the replicas with 0
# The last line is `smoke-summary: {json}` (image size, build times, findings).
#
# Environment (defaults in brackets):
#   SMOKE_BASE_IMAGE     [scalablemap-base:bookworm, made by docker/local-base.sh when missing]
#                        e.g. python:3.11-slim-bookworm where Docker Hub is reachable
#   SMOKE_WHEELS         folder holding torch-<version>+cpu-*.whl [/opt/wheels, then ./.whl, if one has it];
#                        none: torch comes from SMOKE_TORCH_INDEX alone
#   SMOKE_TORCH_INDEX    [https://pypi.org/simple with a wheel folder, else the Dockerfile's default index]
#   SMOKE_WHEEL_PORT     loopback port of the wheel server [47391; a free one if taken (no layer cache then)]
#   SMOKE_IMAGE          [scalablemap-serve:cpu-smoke]   SMOKE_NGINX_IMAGE [scalablemap-nginx:bookworm, built
#                        from docker/Dockerfile.nginx, when the base is local; else nginx:1.27.5-alpine]
#   SMOKE_REPLICAS [3]   SMOKE_GRACE [40] (s, = compose stop_grace_period)   SMOKE_IMAGE_SIZE [320x180]
#   SMOKE_BUILD_TIMEOUT [2400] (s per image build)   SMOKE_CUDA_IMAGE [scalablemap-serve:cuda-smoke]
#   SMOKE_CUDA_TORCH_INDEX [the Dockerfile's default, the cu126 index]
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD

MODE=full
case "${1:-}" in
    "") ;;
    --no-compose) MODE=container ;;
    --cuda-build) MODE=cuda ;;  # not run by the tests: a multi-GB download
    -h|--help) sed -n '2,/^set -euo/p' "$0" | sed '$d; s/^# \{0,1\}//'; exit 0 ;;
    *) echo "usage: $0 [--no-compose | --cuda-build]" >&2; exit 2 ;;
esac

LOCAL_BASE=scalablemap-base:bookworm
BASE=${SMOKE_BASE_IMAGE:-$LOCAL_BASE}
IMAGE=${SMOKE_IMAGE:-scalablemap-serve:cpu-smoke}
REPLICAS=${SMOKE_REPLICAS:-3}
GRACE=${SMOKE_GRACE:-40}
BUILD_TIMEOUT=${SMOKE_BUILD_TIMEOUT:-2400}
SAMPLE_SIZE=${SMOKE_IMAGE_SIZE:-320x180}
PREFIX=scalablemap-smoke
PROJECT=scalablemapsmoke
TORCH_VERSION=$(sed -n 's/^torch==\([^ ;#]*\).*/\1/p' constraints.txt)
export DOCKER_BUILDKIT=${DOCKER_BUILDKIT:-0}   # the classic builder: no frontend image to pull
T_START=$(date +%s)
TMP=$(mktemp -d /tmp/scalablemap-smoke.XXXXXX)
WHEEL_PID=
COMPOSE_UP=0
declare -A S   # summary fields (JSON values)

log() { printf '[smoke %4ds] %s\n' "$(( $(date +%s) - T_START ))" "$*" >&2; }
fail() { log "FAILED: $*"; exit 1; }
jstr() { python3 -c 'import json,sys; print(json.dumps(sys.argv[1]))' "$1"; }

if docker compose version >/dev/null 2>&1; then COMPOSE=(docker compose)
elif command -v docker-compose >/dev/null; then COMPOSE=(docker-compose)
else COMPOSE=(); fi
COMPOSE_CMD=()   # set once the images and the port are known
compose() { "${COMPOSE_CMD[@]}" "$@"; }

cleanup() {
    local rc=$?
    set +e
    if [[ $rc != 0 ]]; then
        if docker inspect "$PREFIX-cpu" >/dev/null 2>&1; then
            log "last log lines of $PREFIX-cpu:"
            docker logs --tail 30 "$PREFIX-cpu" 2>&1 | sed 's/^/    /' >&2
        fi
        [[ $COMPOSE_UP == 1 ]] && { log "last compose log lines:"; compose logs --tail 15 2>&1 | sed 's/^/    /' >&2; }
    fi
    docker rm -f "$PREFIX-synth" "$PREFIX-cpu" >/dev/null 2>&1
    [[ $COMPOSE_UP == 1 ]] && compose down -v --remove-orphans --timeout 10 >/dev/null 2>&1
    [[ -n $WHEEL_PID ]] && kill "$WHEEL_PID" 2>/dev/null
    rm -rf "$TMP"
    exit $rc
}
trap cleanup EXIT
trap 'exit 130' INT TERM

free_port() { python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])'; }
port_free() { python3 -c 'import socket,sys; s=socket.socket(); s.bind(("127.0.0.1",int(sys.argv[1])))' "$1" 2>/dev/null; }

# timed_build NAME LOGFILE docker-build-args...: runs `docker build`, sets BUILD_S, shows the log tail on failure
timed_build() {
    local name=$1 logf=$2; shift 2
    local t0; t0=$(date +%s)
    log "building $name (log: docker build output, shown on failure)"
    # --force-rm: a failed step leaves no stopped container behind
    if ! timeout "$BUILD_TIMEOUT" docker build --force-rm "$@" >"$logf" 2>&1; then
        tail -n 60 "$logf" >&2
        fail "docker build of $name"
    fi
    BUILD_S=$(( $(date +%s) - t0 ))
    log "built $name in ${BUILD_S} s"
}

# ---------------------------------------------------------------- preflight
docker info >/dev/null 2>&1 || fail "no Docker daemon answers (docker/ensure-dockerd.sh starts one)"
command -v python3 >/dev/null || fail "python3 is needed on the host"
[[ -n $TORCH_VERSION ]] || fail "no torch pin in constraints.txt"
if ! [[ $REPLICAS =~ ^[0-9]+$ ]] || (( REPLICAS < 2 )); then
    fail "SMOKE_REPLICAS=$REPLICAS: the load-balancing check needs 2 or more"
fi
if [[ $MODE == full && ${#COMPOSE[@]} == 0 ]]; then
    fail "neither 'docker compose' nor docker-compose is installed (or run with --no-compose)"
fi

# ---------------------------------------------------------------- 1. base image
t0=$(date +%s)
if [[ $BASE == "$LOCAL_BASE" ]]; then
    docker image inspect "$BASE" >/dev/null 2>&1 && S[base_cached]=true || S[base_cached]=false
    docker/local-base.sh "$BASE"
fi
S[base_image_s]=$(( $(date +%s) - t0 ))

# ---------------------------------------------------------------- helpers for steps 2-4
# setup_wheels: BUILD_ARGS for the CPU image; serves the wheel folder on 127.0.0.1 when there is one
setup_wheels() {
    WHEELS=${SMOKE_WHEELS-}
    if [[ -z $WHEELS ]]; then
        for d in /opt/wheels "$ROOT/.whl"; do
            compgen -G "$d/torch-${TORCH_VERSION}+cpu-*.whl" >/dev/null && { WHEELS=$d; break; }
        done
    fi
    BUILD_ARGS=(--network host --build-arg "BASE_IMAGE=$BASE")
    if [[ -n $WHEELS ]]; then
        compgen -G "$WHEELS/torch-${TORCH_VERSION}+*.whl" >/dev/null || fail "no torch-${TORCH_VERSION}+* wheel in $WHEELS"
        WHEEL_PORT=${SMOKE_WHEEL_PORT:-47391}
        port_free "$WHEEL_PORT" || WHEEL_PORT=$(free_port)
        # a loopback-only file server for the wheel folder (pip reads its directory listing as --find-links)
        python3 -c '
import functools, http.server, sys
class Quiet(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args):
        pass
handler = functools.partial(Quiet, directory=sys.argv[1])
http.server.ThreadingHTTPServer(("127.0.0.1", int(sys.argv[2])), handler).serve_forever()
' "$WHEELS" "$WHEEL_PORT" 2>"$TMP/wheels.log" &
        WHEEL_PID=$!
        for _ in $(seq 50); do
            python3 -c 'import sys,urllib.request; urllib.request.urlopen(sys.argv[1], timeout=1)' \
                "http://127.0.0.1:$WHEEL_PORT/" 2>/dev/null && break
            kill -0 "$WHEEL_PID" 2>/dev/null || { cat "$TMP/wheels.log" >&2; fail "wheel server did not start"; }
            sleep 0.2
        done
        TORCH_INDEX=${SMOKE_TORCH_INDEX:-https://pypi.org/simple}
        BUILD_ARGS+=(--build-arg "TORCH_INDEX=$TORCH_INDEX" --build-arg "TORCH_FIND_LINKS=http://127.0.0.1:$WHEEL_PORT/")
        log "torch from $WHEELS (served on 127.0.0.1:$WHEEL_PORT), its dependencies from $TORCH_INDEX"
    elif [[ -n ${SMOKE_TORCH_INDEX-} ]]; then
        BUILD_ARGS+=(--build-arg "TORCH_INDEX=$SMOKE_TORCH_INDEX")
    fi
}

# make_sample IMAGE: one synthetic six-camera sample in $TMP/sample, made by `scalablemap synth` in the image
make_sample() {
    rm -rf "$TMP/sample"
    docker rm -f "$PREFIX-synth" >/dev/null 2>&1 || true
    log "scalablemap synth (1 sample, $SAMPLE_SIZE) inside $1"
    timeout 300 docker run --name "$PREFIX-synth" --network none --entrypoint scalablemap "$1" \
        synth --out /tmp/sample --samples 1 --seed 7 --image-size "$SAMPLE_SIZE" --workers 1 >"$TMP/synth.log" 2>&1 \
        || { tail -n 30 "$TMP/synth.log" >&2; fail "scalablemap synth in the image"; }
    docker cp "$PREFIX-synth:/tmp/sample" "$TMP/sample" >/dev/null
    docker rm "$PREFIX-synth" >/dev/null
    [[ -s $TMP/sample/manifest.jsonl ]] || fail "no manifest.jsonl from synth"
}

# check_container KEY IMAGE [docker run options...]: healthy, predicts, PID 1 non-root, SIGTERM under load
check_container() {
    local key=$1 image=$2; shift 2
    local name=$PREFIX-cpu t0 port url health status cmdline uids gids
    docker rm -f "$name" >/dev/null 2>&1 || true
    docker run -d --name "$name" -p 127.0.0.1::8000 --stop-timeout "$GRACE" \
        --read-only --tmpfs /tmp --cap-drop ALL --security-opt no-new-privileges "$@" "$image" >/dev/null
    t0=$(date +%s)
    port=$(docker port "$name" 8000/tcp | sed -n 's/^127\.0\.0\.1:\([0-9]*\)$/\1/p' | head -n 1)
    [[ -n $port ]] || fail "no 127.0.0.1 port published for $name"
    url=http://127.0.0.1:$port
    log "container $name ($image) on $url; waiting for HEALTHCHECK"
    health=starting
    while (( $(date +%s) - t0 < 240 )); do
        health=$(docker inspect -f '{{if .State.Health}}{{.State.Health.Status}}{{else}}none{{end}}' "$name")
        [[ $(docker inspect -f '{{.State.Running}}' "$name") == true ]] || fail "the container exited"
        [[ $health == healthy || $health == unhealthy || $health == none ]] && break
        sleep 1
    done
    [[ $health == healthy ]] || fail "health is '$health' after $(( $(date +%s) - t0 )) s"
    S[${key}healthy_after_s]=$(( $(date +%s) - t0 ))
    log "healthy after ${S[${key}healthy_after_s]} s"

    S[${key}predict]=$(python3 docker/smoke.py predict --url "$url" --sample "$TMP/sample") \
        || fail "prediction: ${S[${key}predict]:-}"
    log "prediction: ${S[${key}predict]}"

    status=$(docker exec "$name" cat /proc/1/status)
    cmdline=$(docker exec "$name" sh -c "tr '\\0' ' ' < /proc/1/cmdline")
    cmdline=${cmdline% }
    uids=$(awk '/^Uid:/ {print $2, $3, $4, $5}' <<<"$status")
    gids=$(awk '/^Gid:/ {print $2, $3, $4, $5}' <<<"$status")
    [[ $uids == "1000 1000 1000 1000" ]] || fail "PID 1 runs with uids '$uids'"
    [[ $cmdline == *"scalablemap serve"* ]] || fail "PID 1 is '$cmdline', not scalablemap serve"
    S[${key}pid1]=$(jstr "uid $uids, gid $gids: $cmdline")
    log "PID 1: ${S[${key}pid1]}"

    log "docker stop (SIGTERM) under load"
    S[${key}drain]=$(python3 docker/smoke.py drain --url "$url" --sample "$TMP/sample" --container "$name" \
        --grace "$GRACE") || fail "drain: ${S[${key}drain]:-}"
    log "drain: ${S[${key}drain]}"
    docker rm "$name" >/dev/null
}

print_summary() {
    S[total_s]=$(( $(date +%s) - T_START ))
    local summary="{" k
    for k in "${!S[@]}"; do summary+="\"$k\": ${S[$k]}, "; done
    echo "smoke-summary: ${summary%, }}"
}

# ---------------------------------------------------------------- CUDA: build, then what a CPU-only host can check
if [[ $MODE == cuda ]]; then
    CUDA_IMAGE=${SMOKE_CUDA_IMAGE:-scalablemap-serve:cuda-smoke}
    CUDA_ARGS=(--network host --build-arg "BASE_IMAGE=$BASE")
    [[ -n ${SMOKE_CUDA_TORCH_INDEX-} ]] && CUDA_ARGS+=(--build-arg "TORCH_INDEX=$SMOKE_CUDA_TORCH_INDEX")
    timed_build "$CUDA_IMAGE" "$TMP/build-cuda.log" "${CUDA_ARGS[@]}" -f docker/Dockerfile.cuda -t "$CUDA_IMAGE" .
    S[cuda_build_s]=$BUILD_S
    S[cuda_image_bytes]=$(docker image inspect -f '{{.Size}}' "$CUDA_IMAGE")
    S[cuda_torch]=$(jstr "$(docker run --rm --network none --entrypoint python "$CUDA_IMAGE" -c \
        'import torch; print(torch.__version__, "cuda", torch.version.cuda, "available", torch.cuda.is_available())')")
    S[cuda_selfcheck]=$(grep -o '{"check": "selfcheck".*}' "$TMP/build-cuda.log" | tail -n 1 || true)
    [[ -n ${S[cuda_selfcheck]} ]] || S[cuda_selfcheck]=null   # cached layer: it ran in an earlier build
    log "CUDA image $CUDA_IMAGE: $(( S[cuda_image_bytes] / 1000000 )) MB, built in ${S[cuda_build_s]} s"
    # no --gpus here: with its default SCALABLEMAP_DEVICE=cuda the server must fail its model load (exit 3)
    rc=0; timeout 300 docker run --rm --network none "$CUDA_IMAGE" >"$TMP/cuda-nogpu.log" 2>&1 || rc=$?
    [[ $rc == 3 ]] || { tail -n 20 "$TMP/cuda-nogpu.log" >&2; fail "without a GPU the CUDA image exited $rc, not 3"; }
    S[cuda_without_gpu_exit_code]=$rc
    # the runtime stage, the entrypoint and the drain on the CPU (SCALABLEMAP_DEVICE=cpu)
    make_sample "$CUDA_IMAGE"
    check_container cuda_on_cpu_ "$CUDA_IMAGE" -e SCALABLEMAP_DEVICE=cpu
    print_summary
    exit 0
fi

# ---------------------------------------------------------------- 2. CPU image
setup_wheels
timed_build "$IMAGE" "$TMP/build-cpu.log" "${BUILD_ARGS[@]}" -f docker/Dockerfile.cpu -t "$IMAGE" .
S[cpu_build_s]=$BUILD_S
S[cpu_build_cached_steps]=$(grep -c -- '---> Using cache' "$TMP/build-cpu.log" || true)
S[image]=$(jstr "$IMAGE")
S[base]=$(jstr "$BASE")
S[image_bytes]=$(docker image inspect -f '{{.Size}}' "$IMAGE")
S[build_selfcheck]=$(grep -o '{"check": "selfcheck".*}' "$TMP/build-cpu.log" | tail -n 1 || true)
[[ -n ${S[build_selfcheck]} ]] || S[build_selfcheck]=null   # cached layer: it ran in an earlier build
log "image $IMAGE: ${S[image_bytes]} bytes ($(( S[image_bytes] / 1000000 )) MB)"

user=$(docker image inspect -f '{{.Config.User}}' "$IMAGE")
[[ ${user%%:*} != "" && ${user%%:*} != root && ${user%%:*} != 0 ]] || fail "image USER is '$user'"
torch_v=$(docker run --rm --network none --entrypoint python "$IMAGE" -c 'import torch; print(torch.__version__)')
S[torch]=$(jstr "$torch_v")
if [[ -n $WHEELS && $torch_v != *+cpu ]]; then fail "the image has torch $torch_v, not the +cpu wheel"; fi
if docker run --rm --network none --entrypoint sh "$IMAGE" -c 'pip list 2>/dev/null | grep -qi "^nvidia-"'; then
    fail "CUDA libraries (nvidia-* packages) in the CPU image"
fi

# ---------------------------------------------------------------- 3. a synthetic sample, made by the image
make_sample "$IMAGE"

# ---------------------------------------------------------------- 4. the container
check_container "" "$IMAGE"

# ---------------------------------------------------------------- 5. compose: replicas behind nginx
if [[ $MODE == full ]]; then
    if [[ -n ${SMOKE_NGINX_IMAGE-} ]]; then
        NGINX_IMAGE=$SMOKE_NGINX_IMAGE
    elif [[ $BASE == "$LOCAL_BASE" ]]; then
        NGINX_IMAGE=scalablemap-nginx:bookworm
        timed_build "$NGINX_IMAGE" "$TMP/build-nginx.log" --network host --build-arg "BASE_IMAGE=$BASE" \
            -f docker/Dockerfile.nginx -t "$NGINX_IMAGE" docker
        S[nginx_build_s]=$BUILD_S
    else
        NGINX_IMAGE=nginx:1.27.5-alpine
    fi
    S[nginx_image]=$(jstr "$NGINX_IMAGE")
    LB_PORT=$(free_port)
    COMPOSE_CMD=(env "SCALABLEMAP_IMAGE=$IMAGE" "NGINX_IMAGE=$NGINX_IMAGE" SCALABLEMAP_LB_ADDR=127.0.0.1
                 "SCALABLEMAP_LB_PORT=$LB_PORT" "${COMPOSE[@]}" -p "$PROJECT" -f docker/compose.yaml)
    compose down -v --remove-orphans --timeout 10 >/dev/null 2>&1 || true
    log "compose (${COMPOSE[*]}): $REPLICAS replicas + $NGINX_IMAGE on 127.0.0.1:$LB_PORT"
    COMPOSE_UP=1
    t0=$(date +%s)
    timeout 420 "${COMPOSE_CMD[@]}" up -d --no-build --scale "scalablemap=$REPLICAS" >"$TMP/compose-up.log" 2>&1 \
        || { tail -n 30 "$TMP/compose-up.log" >&2; fail "compose up"; }
    S[compose_up_s]=$(( $(date +%s) - t0 ))
    mapfile -t replicas < <(compose ps -q scalablemap)
    (( ${#replicas[@]} == REPLICAS )) || fail "${#replicas[@]} replicas running, expected $REPLICAS"
    for c in "${replicas[@]}"; do
        [[ $(docker inspect -f '{{.State.Health.Status}}' "$c") == healthy ]] || fail "replica $c is not healthy"
    done
    ids=$(IFS=,; echo "${replicas[*]}")
    S[spread]=$(python3 docker/smoke.py spread --url "http://127.0.0.1:$LB_PORT" --sample "$TMP/sample" \
        --containers "$ids" --requests $(( 8 * REPLICAS ))) || fail "spread: ${S[spread]:-}"
    log "load balancing: ${S[spread]}"
    timeout $(( GRACE + 60 )) "${COMPOSE_CMD[@]}" stop --timeout "$GRACE" >/dev/null 2>&1 || fail "compose stop"
    codes=$(for c in "${replicas[@]}"; do docker inspect -f '{{.State.ExitCode}}' "$c"; done | sort -u | paste -sd,)
    [[ $codes == 0 ]] || fail "replica exit codes after compose stop: $codes"
    S[compose_stop_exit_codes]=$(jstr "$codes")
    compose down -v --remove-orphans --timeout 10 >/dev/null 2>&1
    COMPOSE_UP=0
fi

log "all checks passed in $(( $(date +%s) - T_START )) s; image ${S[image_bytes]} bytes, built in" \
    "${S[cpu_build_s]} s (base image step ${S[base_image_s]} s)"
print_summary
