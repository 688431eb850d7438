#!/bin/sh
# Build the VCM tool against Debian's CGAL (header-only, >= 5) and Eigen:
#   apt-get install g++ libcgal-dev libeigen3-dev
#   sh bench/vcm/build.sh [OUTPUT]      (default ~/.cache/mslnet/vcm/vcm_tool)
# mslcore.evaluation.baselines.build_vcm_tool() runs this on first use; the binary is never committed.
set -eu
here=$(cd "$(dirname "$0")" && pwd)
out=${1:-${MSLNET_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/mslnet}/vcm/vcm_tool}
mkdir -p "$(dirname "$out")"
eigen=/usr/include/eigen3
[ -d "$eigen" ] || { echo "Eigen headers not found at $eigen (apt-get install libeigen3-dev)" >&2; exit 1; }
[ -f /usr/include/CGAL/vcm_estimate_edges.h ] || { echo "CGAL headers not found (apt-get install libcgal-dev)" >&2; exit 1; }
${CXX:-g++} -std=c++17 -O2 -DNDEBUG -DCGAL_EIGEN3_ENABLED -I"$eigen" "$here/vcm_tool.cpp" -o "$out.tmp" -lgmp -lmpfr
mv "$out.tmp" "$out"
echo "$out"
