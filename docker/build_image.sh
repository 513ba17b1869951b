#!/usr/bin/env bash
# Builds the skupatch image from docker/Dockerfile (FROM scratch) without any image registry: stages
# rootfs/ with the binary, the libraries `ldd` resolves for it (and the dynamic loader), the shipped
# checkpoint and a writable data directory, then runs `podman build` (or docker).
# Usage: docker/build_image.sh [path/to/skupatch] [tag]   (defaults: target/debug/skupatch, skupatch:latest)
set -euo pipefail
cd "$(dirname "$0")/.."
bin=${1:-${CARGO_TARGET_DIR:-target}/debug/skupatch}
tag=${2:-skupatch:latest}
[ -x "$bin" ] || { echo "build_image.sh: no binary at $bin (cargo build --bin skupatch)" >&2; exit 1; }
ctx=$(mktemp -d)
trap 'rm -rf "$ctx"' EXIT
root=$ctx/rootfs
install -D -m 0755 "$bin" "$root/usr/local/bin/skupatch"
# Every resolved library plus the loader, at the paths the binary will look them up.
libs=$(ldd "$bin" | awk '/=> \//{print $3} /^[ \t]*\/.*ld-linux/{print $1}')
for lib in $libs; do
  install -D -m 0755 "$(readlink -f "$lib")" "$root$lib"
done
mkdir -p "$root/opt/skupatch/models" "$root/var/lib/skupatch/data" "$root/tmp"
cp -r models/cpu "$root/opt/skupatch/models/cpu"
chmod 1777 "$root/var/lib/skupatch/data" "$root/tmp"
cp docker/Dockerfile "$ctx/Dockerfile"
echo "image rootfs: $(du -sh "$root" | cut -f1) ($(echo "$libs" | wc -w) libraries from ldd)"
if command -v podman >/dev/null; then
  # vfs: works where overlayfs cannot be mounted (inside a container); slower, equally correct.
  podman ${PODMAN_STORAGE_DRIVER:+--storage-driver "$PODMAN_STORAGE_DRIVER"} build -q -t "$tag" "$ctx"
elif command -v docker >/dev/null; then
  docker build -q -t "$tag" "$ctx"
else
  echo "build_image.sh: neither podman nor docker is installed" >&2
  exit 1
fi
echo "built $tag"
