#!/usr/bin/env bash
# One-time setup of a Debian/Ubuntu development machine: system packages dejavu's tests and GPU
# path need (Mesa's lavapipe gives wgpu a Vulkan adapter where there is no GPU), then a build.
set -euo pipefail
cd "$(dirname "$0")/.."
SUDO=""; [[ $(id -u) -ne 0 ]] && SUDO="sudo"
export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update -qq
$SUDO apt-get install -y -qq mesa-vulkan-drivers libvulkan1
cargo build --release --workspace --bins
echo "setup done: try ./target/release/dejavu models"
