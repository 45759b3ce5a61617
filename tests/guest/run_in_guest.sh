#!/usr/bin/env bash
# Runs the vcan test suite (pytest -m vcan) inside a QEMU guest with a real SocketCAN vcan0,
# for hosts whose kernel has no CAN. On a host with AF_CAN, run `pytest -m vcan` directly.
# Usage: tests/guest/run_in_guest.sh [extra pytest args]. Exit status: the guest's pytest's.
set -euo pipefail
repo=$(cd "$(dirname "$0")/../.." && pwd)
GUEST_DIR=${GUEST_DIR:-"$repo/.cache/vcan-guest"}
export GUEST_DIR
"$repo/tests/guest/build_guest.sh"
run=$(mktemp -d "$repo/.cache/guest-run.XXXXXX")
python=${PYTHON:-"$repo/.venv/bin/python"}
cat > "$run/stage2.sh" <<S2
#!/bin/sh
export PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin HOME=$run TMPDIR=$run
date +%s > "$run/t_stage2"
ip link set lo up
mkdir -p /dev/shm && mount -t tmpfs -o mode=1777 tmpfs /dev/shm
# temporary files on the guest's own tmpfs: 9p does not keep open-but-unlinked files (pytest's capture)
mkdir -p /dev/shm/tmp && export TMPDIR=/dev/shm/tmp
ip link add dev vcan0 type vcan && ip link set dev vcan0 mtu 72 && ip link set up vcan0
ip -details link show vcan0 > "$run/vcan0.txt" 2>&1
cd "$repo"
ELASTIC_HIL_IN_GUEST=1 ELASTIC_HIL_GUEST_RUN=$run "$python" -m pytest -m vcan -p no:cacheprovider -q $* > "$run/pytest.log" 2>&1
echo \$? > "$run/rc"
date +%s > "$run/t_done"
sync
poweroff -f
S2
chmod +x "$run/stage2.sh"
t0=$(date +%s)
timeout "${GUEST_TIMEOUT_S:-900}" qemu-system-x86_64 -accel tcg,thread=multi -cpu max -m 2048 -smp 2 \
  -nographic -no-reboot -kernel "$GUEST_DIR/vmlinuz" -initrd "$GUEST_DIR/initrd.gz" \
  -append "console=ttyS0 panic=-1 edd=off quiet stage2=$run/stage2.sh" \
  -virtfs local,path=/,mount_tag=hostroot,security_model=passthrough,id=hostroot,multidevs=remap \
  > "$run/console.log" 2>&1 || true
t1=$(date +%s)
ts=$(cat "$run/t_stage2" 2>/dev/null || echo "$t0"); td=$(cat "$run/t_done" 2>/dev/null || echo "$t1")
echo "guest: boot $((ts - t0)) s, tests (imports included) $((td - ts)) s, total $((t1 - t0)) s;" \
     "vcan0 $(grep -o 'mtu [0-9]*' "$run/vcan0.txt" 2>/dev/null | head -1)"
cat "$run/pytest.log" 2>/dev/null || { echo "guest: no pytest log; console follows"; tail -40 "$run/console.log"; }
rc=$(cat "$run/rc" 2>/dev/null || echo 99)
count=$(grep -Eo '[0-9]+ passed' "$run/pytest.log" 2>/dev/null | tail -1 || true)
echo "guest: pytest exit status $rc, ${count:-0 passed} in the guest (logs in $run)"
exit "$rc"
