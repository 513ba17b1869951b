#!/usr/bin/env bash
# Packaging artwork sources for `skupatch synth --art-dir`: photos, icons, emoji and font families from
# Debian's packages and the npm registry, split by *source* into train/ and test/ so that a validation
# draw (`--split test`) never sees a source that training saw. docs/DATA.md lists each source and its
# licence. Downloads are cached under pretrained/art-cache (checksums in pretrained/art/MANIFEST.tsv);
# synth itself never downloads anything.
#
#   bash scripts/fetch_art.sh            # -> pretrained/art/{train,test}/{photos,stickers,fonts}/<source>/
#
# Never add Debian opencv-doc (the dev set's artwork) or asset packages made for benchmarks or robot
# simulators here.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${ART_DIR:-pretrained/art}
CACHE=${ART_CACHE:-pretrained/art-cache}
mkdir -p "$CACHE/debs" "$CACHE/npm" "$CACHE/x"

# source-name  kind  split  package
SOURCES=$(cat <<'EOF'
gnome-backgrounds photos train deb:gnome-backgrounds
plasma-wallpapers photos train deb:plasma-workspace-wallpapers
ukui-wallpapers photos train deb:ukui-wallpapers
mate-backgrounds photos test deb:mate-backgrounds
oxygen-icons stickers train deb:oxygen-icon-theme
openclipart stickers train deb:openclipart-png
tuxpaint-stamps stickers train deb:tuxpaint-stamps-default
noto-emoji stickers train npm:emoji-datasource-google@16.0.0
tango-icons stickers test deb:tango-icon-theme
openmoji stickers test npm:openmoji@17.0.0
liberation fonts train deb:fonts-liberation2
freefont fonts train deb:fonts-freefont-ttf
urw-base35 fonts train deb:fonts-urw-base35
roboto fonts train deb:fonts-roboto-unhinted
lato fonts train deb:fonts-lato
open-sans fonts test deb:fonts-open-sans
cantarell fonts test deb:fonts-cantarell
carlito fonts test deb:fonts-crosextra-carlito
dejavu fonts test deb:fonts-dejavu-core
EOF
)

need_tools() {
  local missing=()
  command -v rsvg-convert >/dev/null || missing+=(librsvg2-bin)
  if [ ${#missing[@]} -gt 0 ]; then
    apt-get -o DPkg::Lock::Timeout=600 update -qq && apt-get -o DPkg::Lock::Timeout=600 install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
  fi
  python3 -c 'import PIL' 2>/dev/null || python3 -m pip install -q --disable-pip-version-check pillow
}
need_tools

fetch_deb() { # package -> extracted dir
  local pkg=$1 x="$CACHE/x/$1"
  if [ ! -d "$x" ]; then
    (cd "$CACHE/debs" && ls "${pkg}"_*.deb >/dev/null 2>&1 || { apt-get download -qq "$pkg" 2>/dev/null || { apt-get -o DPkg::Lock::Timeout=600 update -qq; apt-get download -qq "$pkg"; }; })
    mkdir -p "$x.tmp" && dpkg-deb -x "$CACHE"/debs/"${pkg}"_*.deb "$x.tmp" && mv "$x.tmp" "$x"
  fi
  echo "$x"
}
fetch_npm() { # name@version -> extracted dir
  local spec=$1 x="$CACHE/x/${1//[@\/]/_}"
  if [ ! -d "$x" ]; then
    (cd "$CACHE/npm" && ls "$(echo "${spec%@*}" | tr -d @ | tr / -)"-*.tgz >/dev/null 2>&1 || npm pack -q "$spec" >/dev/null)
    mkdir -p "$x.tmp" && tar xzf "$CACHE"/npm/"$(echo "${spec%@*}" | tr -d @ | tr / -)"-*.tgz -C "$x.tmp" && mv "$x.tmp" "$x"
  fi
  echo "$x"
}

rm -rf "$OUT.tmp" && mkdir -p "$OUT.tmp"
printf 'source\tkind\tsplit\tpackage\tversion\tsha256\tfiles\n' > "$OUT.tmp/MANIFEST.tsv"
while read -r name kind split pkg; do
  [ -n "$name" ] || continue
  case $pkg in
    deb:*) src=$(fetch_deb "${pkg#deb:}"); file=$(ls "$CACHE"/debs/"${pkg#deb:}"_*.deb)
           version=$(dpkg-deb -f "$file" Version) ;;
    npm:*) src=$(fetch_npm "${pkg#npm:}"); s=${pkg#npm:}; file=$(ls "$CACHE"/npm/"$(echo "${s%@*}" | tr -d @ | tr / -)"-*.tgz)
           version=${s##*@} ;;
  esac
  dest="$OUT.tmp/$split/$kind/$name"
  mkdir -p "$dest"
  case $kind in
    fonts) find "$src" -type f \( -iname '*.ttf' -o -iname '*.otf' \) -exec cp {} "$dest/" \; ;;
    stickers)
      # Icons and emoji: the largest PNG of each (SVG rendered at 128 px), RGBA, at most 128 px.
      if [ "$name" = openmoji ]; then
        find "$src/package/color/svg" -name '*.svg' | sort | sed -n '1,1500p' | while read -r f; do
          rsvg-convert -w 128 -h 128 -f png -o "$dest/$(basename "${f%.svg}").png" "$f" 2>/dev/null || true
        done
      fi ;;
  esac
  python3 - "$kind" "$name" "$src" "$dest" <<'PY'
import os, sys, hashlib
from PIL import Image
kind, name, src, dest = sys.argv[1:]
def files(root, exts):
    for d, _, fs in os.walk(root):
        for f in sorted(fs):
            if f.lower().endswith(exts):
                yield os.path.join(d, f)
if kind == "photos":
    # KDE-style wallpapers ship one picture at many resolutions: keep the largest of each.
    chosen = {}
    for p in sorted(files(src, (".jpg", ".jpeg", ".png", ".webp", ".jxl"))):
        key = p.split("/contents/images")[0] if "/contents/images" in p else p
        size = os.path.getsize(p)
        if key not in chosen or chosen[key][0] < size:
            chosen[key] = (size, p)
    n = 0
    for p in sorted(p for _, p in chosen.values()):
        try:
            im = Image.open(p)
            if min(im.size) < 200:
                continue  # thumbnails and previews
            im = im.convert("RGB")
            im.thumbnail((512, 512))
            key = hashlib.sha1(p[len(src):].encode()).hexdigest()[:12]
            im.save(os.path.join(dest, f"{key}.jpg"), quality=90)
            n += 1
        except Exception as e:
            print(f"fetch_art: skipping {p}: {e}", file=sys.stderr)
elif kind == "stickers" and name != "openmoji":
    # One image per icon name: the largest size of it.
    best = {}
    for p in files(src, (".png",)):
        if "/sheets" in p or "/animations" in p:
            continue
        try:
            w, h = Image.open(p).size
        except Exception:
            continue
        if w < 32 or h < 32 or w > 1024:
            continue
        k = os.path.basename(p)
        if k not in best or best[k][0] < w:
            best[k] = (w, p)
    items = sorted(best.items())
    # At most 3,000 per source, evenly spaced: one clip-art package must not swamp the others.
    step = max(1, -(-len(items) // 3000))
    for k, (w, p) in items[::step]:
        try:
            im = Image.open(p).convert("RGBA")
        except Exception as e:
            print(f"fetch_art: skipping {p}: {e}", file=sys.stderr)
            continue
        im.thumbnail((128, 128))
        im.save(os.path.join(dest, hashlib.sha1(k.encode()).hexdigest()[:12] + ".png"))
PY
  count=$(find "$dest" -type f | wc -l)
  sum=$(sha256sum "$file" | cut -d' ' -f1)
  printf '%s\t%s\t%s\t%s\t%s\t%s\t%s\n' "$name" "$kind" "$split" "${pkg#*:}" "$version" "$sum" "$count" >> "$OUT.tmp/MANIFEST.tsv"
  echo "fetch_art: $split/$kind/$name: $count files ($pkg $version)"
done <<< "$SOURCES"
rm -rf "$OUT" && mv "$OUT.tmp" "$OUT"
echo "fetch_art: done -> $OUT"
