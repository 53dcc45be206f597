#!/usr/bin/env bash
# Bring up the gripper's CAN bus at the configured bitrate (gripper.can_bitrate in your config).
# Usage: sudo deploy/robot-pc/can0-up.sh [bitrate] [interface]
set -euo pipefail
bitrate="${1:-1000000}"
dev="${2:-can0}"
ip link set "$dev" down 2>/dev/null || true
ip link set "$dev" type can bitrate "$bitrate" restart-ms 100
ip link set "$dev" up
ip -details link show "$dev"
