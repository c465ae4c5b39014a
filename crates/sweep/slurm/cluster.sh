#!/usr/bin/env bash
# A single-node Slurm cluster on this machine, as root: munged, slurmctld, slurmd
# on localhost with the slurm.conf generated from slurm.conf.in (node name from
# `hostname -s`, CPUs and memory from `slurmd -C`). The sweep tests submit to it.
#
#   cluster.sh install   apt-get install slurm-wlm munge (Debian), if missing
#   cluster.sh up        start the cluster (no-op when it already answers)
#   cluster.sh down      stop what `up` started and remove its slurm.conf
#
# State (pid files, logs, spool) lives in $COINBENCH_SLURM_STATE (default /tmp/coinbench-slurm).
# The config goes to /etc/slurm/slurm.conf, where every Slurm command finds it; `up`
# refuses to replace a slurm.conf it did not write.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
state="${COINBENCH_SLURM_STATE:-/tmp/coinbench-slurm}"
conf=/etc/slurm/slurm.conf
marker="# Written by coinbench crates/sweep/slurm/cluster.sh"

need_root() {
  [ "$(id -u)" = 0 ] || { echo "cluster.sh: $1 needs root (it starts munged, slurmctld and slurmd as root)" >&2; exit 1; }
}

install() {
  if command -v sbatch >/dev/null && command -v slurmctld >/dev/null && command -v slurmd >/dev/null && command -v munged >/dev/null; then
    echo "slurm-wlm and munge present"; return
  fi
  need_root install
  apt-get update -q
  DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends slurm-wlm munge
}

answers() { sinfo -h -o '%T' 2>/dev/null | grep -qE 'idle|mix|alloc'; }

up() {
  need_root up
  for cmd in sbatch slurmctld slurmd munged; do
    command -v "$cmd" >/dev/null || { echo "cluster.sh: \`$cmd\` is missing: run \`$0 install\` (Debian: apt-get install slurm-wlm munge)" >&2; exit 1; }
  done
  if [ -f "$conf" ] && ! head -1 "$conf" | grep -qF "$marker"; then
    echo "cluster.sh: $conf belongs to another cluster; not replacing it (the tests use whatever cluster it names)" >&2
    exit 1
  fi
  if [ -f "$conf" ] && answers; then echo "slurm cluster already up ($conf)"; return; fi
  mkdir -p "$state/ctld" "$state/d" /etc/slurm

  # munge: the key the package made, or a new one; the daemon as the munge user.
  if [ ! -S /run/munge/munge.socket.2 ] || ! munge -n >/dev/null 2>&1; then
    [ -f /etc/munge/munge.key ] || runuser -u munge -- mungekey --create
    mkdir -p /run/munge /var/log/munge /var/lib/munge
    chown munge:munge /run/munge /var/log/munge /var/lib/munge
    runuser -u munge -- /usr/sbin/munged
    touch "$state/munged-started-here"
  fi

  local node nodeline
  node="$(hostname -s)"
  nodeline="$(slurmd -C | head -1)"
  case "$nodeline" in "NodeName=$node "*) ;; *) echo "cluster.sh: slurmd -C says \`$nodeline\`, expected NodeName=$node" >&2; exit 1;; esac
  sed -e "s|@NODE@|$node|g" -e "s|@STATE@|$state|g" -e "s|@NODELINE@|$nodeline|" "$here/slurm.conf.in" > "$conf"

  slurmctld -f "$conf"
  slurmd -f "$conf"
  for _ in $(seq 60); do
    if answers; then
      echo "slurm cluster up: $(sinfo -h -o '%P %D node(s) %c cpus %m MB %T')"
      return
    fi
    sleep 0.5
  done
  echo "cluster.sh: the node did not come up within 30 s; logs: $state/slurmctld.log $state/slurmd.log" >&2
  tail -5 "$state/slurmctld.log" "$state/slurmd.log" >&2 || true
  exit 1
}

stop_pid_file() {
  local file="$1"
  [ -f "$file" ] || return 0
  local pid; pid="$(cat "$file")"
  if kill -0 "$pid" 2>/dev/null; then
    kill "$pid"
    for _ in $(seq 50); do kill -0 "$pid" 2>/dev/null || break; sleep 0.1; done
  fi
  rm -f "$file"
}

down() {
  need_root down
  if [ -f "$conf" ] && ! head -1 "$conf" | grep -qF "$marker"; then
    echo "cluster.sh: $conf is not this script's; leaving that cluster alone" >&2; exit 1
  fi
  stop_pid_file "$state/slurmd.pid"
  stop_pid_file "$state/slurmctld.pid"
  if [ -f "$state/munged-started-here" ]; then
    stop_pid_file /run/munge/munged.pid
    rm -f "$state/munged-started-here"
  fi
  rm -f "$conf"
  echo "slurm cluster down"
}

case "${1:-}" in
  install) install ;;
  up) up ;;
  down) down ;;
  *) echo "usage: $0 install|up|down" >&2; exit 2 ;;
esac
