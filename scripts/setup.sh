#!/usr/bin/env bash
# One-time setup of a Debian/Ubuntu development machine: system packages dejavu's tests and GPU
# path need (C and C++ compilers for usearch and the C client's examples; Mesa's lavapipe gives wgpu a Vulkan adapter where there is no GPU; GStreamer for
# the camera and video source), the Python ROS 2 bag writer the bag tests use, then a build
# with dejavu-ingest's `gstreamer` feature.
set -euo pipefail
cd "$(dirname "$0")/.."
SUDO=""; [[ $(id -u) -ne 0 ]] && SUDO="sudo"
export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update -qq
$SUDO apt-get install -y -qq gcc g++ mesa-vulkan-drivers libvulkan1 \
  libgstreamer1.0-dev libgstreamer-plugins-base1.0-dev gstreamer1.0-plugins-base \
  gstreamer1.0-plugins-good gstreamer1.0-tools
python3 -m pip install --user -q mcap mcap-ros2-support || echo "setup: pip install mcap mcap-ros2-support failed (only the bag tests need it)"
python3 -m pip install --user -q iceoryx2==0.10.0 numpy ./clients/python || echo "setup: pip install of the Python client failed (only its tests need it)"
# One build with the feature: the dependencies' features are resolved once for the workspace
# (a separate `-p dejavu-ingest` build would resolve them for ingest alone and rebuild most).
cargo build --release --workspace --features dejavu-ingest/gstreamer
echo "setup done: try ./target/release/dejavu models"
