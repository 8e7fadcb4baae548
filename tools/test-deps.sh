#!/usr/bin/env bash
# The system packages the test suite needs beside pip's, installed only when missing
# (Debian's apt-get; run as root, as CI does). Each service's test peer adds its line here:
# the README's test command and .ci/run both call this script.
set -euo pipefail
cd "$(dirname "$0")/.."

need=()
# pyrealsense2 (the realsense extra, tested through its software device) needs libusb
ldconfig -p | grep -q libusb-1.0.so.0 || need+=(libusb-1.0-0)

if ((${#need[@]})); then
  echo "test-deps: apt-get install ${need[*]}"
  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need[@]}" >/dev/null
fi
