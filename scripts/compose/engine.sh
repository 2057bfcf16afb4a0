#!/usr/bin/env bash
# Make a Docker engine and compose available for `make compose-test`, and stop only what we began.
#   engine.sh start   use the running engine, or install Debian's docker.io + docker-compose
#                     (as root) and start dockerd in the background
#   engine.sh stop    stop dockerd if `start` started it
set -euo pipefail
state=${SLR_COMPOSE_STATE:-build/compose}
mkdir -p "$state"
pidfile=$state/dockerd.pid

need_root() {
  if [ "$(id -u)" != 0 ]; then
    echo "engine.sh: $1 needs root (or start a Docker engine yourself and rerun)" >&2
    exit 2
  fi
}

apt_install() {
  need_root "installing $*"
  echo "engine.sh: installing $* from Debian" >&2
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "$@" >/dev/null
}

compose_available() { docker compose version >/dev/null 2>&1 || docker-compose version >/dev/null 2>&1; }

start() {
  if docker info >/dev/null 2>&1; then
    echo "engine.sh: using the running Docker engine" >&2
    rm -f "$pidfile"  # left by an aborted run: that dockerd is not ours to stop
  else
    command -v dockerd >/dev/null 2>&1 || apt_install docker.io
    need_root "starting dockerd"
    echo "engine.sh: starting dockerd (log: $state/dockerd.log)" >&2
    nohup dockerd >"$state/dockerd.log" 2>&1 &
    echo $! >"$pidfile"
    for _ in $(seq 1 60); do
      docker info >/dev/null 2>&1 && break
      sleep 1
    done
    docker info >/dev/null 2>&1 || { tail -n 20 "$state/dockerd.log" >&2; exit 1; }
  fi
  compose_available || apt_install docker-compose
}

stop() {
  [ -f "$pidfile" ] || { echo "engine.sh: the engine was running before; left alone" >&2; return; }
  pid=$(cat "$pidfile")
  rm -f "$pidfile"
  if [ "$(cat "/proc/$pid/comm" 2>/dev/null)" != dockerd ]; then
    echo "engine.sh: pid $pid is no longer our dockerd; nothing to stop" >&2
    return
  fi
  echo "engine.sh: stopping the dockerd we started (pid $pid)" >&2
  kill "$pid" 2>/dev/null || true
  for _ in $(seq 1 30); do kill -0 "$pid" 2>/dev/null || break; sleep 1; done
  kill -9 "$pid" 2>/dev/null || true
}

case "${1:-}" in
  start) start ;;
  stop) stop ;;
  *) echo "usage: $0 start|stop" >&2; exit 2 ;;
esac
