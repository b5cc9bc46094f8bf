#!/usr/bin/env bash
# Build PANDA's three binaries (pandaPIparser, pandaPIgrounder, pandaPIengine) from a source tree
# into a cache outside the clone, keyed by the source's content hash, so a second build is instant.
#   deploy/panda/build.sh [SRC]      SRC: $PANDA_SRC, else ../shared/vendor/pandapi
#   cache: $HTNLIFT_PANDA_CACHE, else ~/.cache/htnlift/panda; the build is <cache>/<hash>/bin and
#   <cache>/current points at the last one built (the planner finds it there by default).
# The build steps are those of the IPC 2023 entry's recipe (ppro-to-agl-gbfs-add.def).
set -euo pipefail
src=${1:-${PANDA_SRC:-../shared/vendor/pandapi}}
cache=${HTNLIFT_PANDA_CACHE:-$HOME/.cache/htnlift/panda}
for part in 00-parser 01-grounder 04-panda-base; do
  [ -d "$src/$part" ] || { echo "panda: $src is not a PANDA source tree (no $part/); set PANDA_SRC" >&2; exit 2; }
done
src=$(cd "$src" && pwd)
hash=$(cd "$src" && find . -type f -print0 | LC_ALL=C sort -z | xargs -0 sha256sum | sha256sum | cut -c1-16)
out="$cache/$hash"
if [ -x "$out/bin/pandaPIengine" ] && [ -x "$out/bin/pandaPIgrounder" ] && [ -x "$out/bin/pandaPIparser" ]; then
  ln -sfn "$hash" "$cache/current"
  echo "panda: already built from this source ($hash): $out/bin"
  exit 0
fi
need=()
for tool in g++ make cmake bison flex gengetopt unzip patch; do command -v "$tool" >/dev/null || need+=("$tool"); done
if [ ${#need[@]} -gt 0 ]; then
  pkgs="${need[*]}"
  echo "panda: installing the Debian build packages it needs: $pkgs"
  if [ "$(id -u)" = 0 ]; then
    apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y -q $pkgs
  else
    echo "panda: run as root, or install them yourself: apt-get install $pkgs" >&2; exit 2
  fi
fi
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
cp -r "$src" "$work/src"  # the source may be read-only; the build writes beside it
chmod -R u+w "$work/src"
jobs=$(nproc 2>/dev/null || echo 2)
log="$work/build.log"
echo "panda: building from $src ($hash) with $jobs jobs; about 5 minutes on two cores (log: $cache/build-$hash.log)"
mkdir -p "$cache"
(
  set -e
  cd "$work/src/00-parser" && make -j"$jobs"
  cd "$work/src/01-grounder/cpddl" && make boruvka opts bliss lpsolve && make -j"$jobs"
  cd "$work/src/01-grounder/src" && make -j"$jobs"
  mkdir -p "$work/src/04-panda-base/src/bin" && cd "$work/src/04-panda-base/src/bin" && cmake .. && make -j"$jobs"
) > "$log" 2>&1 || { cp "$log" "$cache/build-$hash.log"; tail -30 "$log" >&2; echo "panda: build failed (log: $cache/build-$hash.log)" >&2; exit 1; }
cp "$log" "$cache/build-$hash.log"
mkdir -p "$work/bin"
for name in pandaPIparser pandaPIgrounder pandaPIengine; do
  found=$(find "$work/src" -type f -name "$name" -perm -u+x | head -1)
  [ -n "$found" ] || { echo "panda: the build made no $name" >&2; exit 1; }
  cp "$found" "$work/bin/$name"
done
rm -rf "$out.tmp" && mkdir -p "$out.tmp" && mv "$work/bin" "$out.tmp/bin" && rm -rf "$out" && mv "$out.tmp" "$out"
ln -sfn "$hash" "$cache/current"
echo "panda: built $out/bin"
