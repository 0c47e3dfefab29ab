#!/usr/bin/env bash
# FFmpeg's shared libraries for torchcodec, LeRobot's default video decoder (about 5x PyAV's speed
# per camera sample: benchmarks/results/dataloader/); without them LeRobot falls back to PyAV and
# prints torchcodec's load traceback. Installed from Debian's packages when this runs as root on
# a Debian-like system and they are missing; otherwise one line says what to do. Never fails setup.
set -u
if ldconfig -p 2>/dev/null | grep -q 'libavutil\.so\.'; then
    exit 0
fi
if [ "$(id -u)" = 0 ] && command -v apt-get > /dev/null; then
    echo "installing FFmpeg's libraries for torchcodec (apt-get install ffmpeg)"
    if (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends ffmpeg) > /dev/null 2>&1; then
        exit 0
    fi
    echo "note: apt-get could not install ffmpeg; videos decode with PyAV (slower on a cold frame cache)"
else
    echo "note: no FFmpeg libraries found; videos decode with PyAV (install your system's ffmpeg for torchcodec)"
fi
exit 0
