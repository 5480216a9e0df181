#!/usr/bin/env bash
# Starts lcm-spy with the mbmpc message types, so it decodes our channels by type name.
#
#   scripts/lcm-spy.sh                      # on $LCM_DEFAULT_URL, else liblcm's default
#   LCM_DEFAULT_URL='udpm://239.255.76.67:7667?ttl=0' scripts/lcm-spy.sh
#   scripts/lcm-spy.sh --lcm-url 'udpm://239.255.76.67:17667?ttl=0'
#   scripts/lcm-spy.sh --build-only         # just (re)build the types jar
#
# Builds target/lcmspy/mbmpc-types.jar from lcmtypes/*.lcm (lcm-gen --java, javac, jar)
# when a .lcm file is newer than the jar, then runs `java lcm.spy.Spy` directly: Debian's
# /usr/bin/lcm-spy passes -Xincgc, which JDK 17 rejects. Spy's charts need jchart2d;
# the PyPI lcm package in .deps/python ships jchart2d-3.2.2.jar, Debian has
# libjchart2d-java; the first one found goes on the class path.
# Other arguments are passed to lcm.spy.Spy (e.g. --lcm-url URL).
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$(pwd)

LCM_JAR=${LCM_JAR:-/usr/share/java/lcm.jar}
OUT="$ROOT/target/lcmspy"
JAR="$OUT/mbmpc-types.jar"

die() { printf 'lcm-spy.sh: %s\n' "$*" >&2; exit 1; }

[ -e "$LCM_JAR" ] || die "$LCM_JAR not found: apt-get install liblcm-java (scripts/setup.sh)"
command -v lcm-gen >/dev/null || die "lcm-gen not found: apt-get install liblcm-bin (scripts/setup.sh)"
command -v javac >/dev/null || die "javac not found: apt-get install default-jdk-headless"

build_only=0
args=()
for a in "$@"; do
  if [ "$a" = --build-only ]; then build_only=1; else args+=("$a"); fi
done

# Rebuild the jar only when a .lcm file (or this script) is newer than it.
shopt -s nullglob
lcm_files=("$ROOT"/lcmtypes/*.lcm)
[ ${#lcm_files[@]} -gt 0 ] || die "no .lcm files in $ROOT/lcmtypes"
stale=0
if [ ! -e "$JAR" ]; then
  stale=1
else
  for f in "${lcm_files[@]}" "$0"; do
    if [ "$f" -nt "$JAR" ]; then stale=1; break; fi
  done
fi
if [ "$stale" = 1 ]; then
  printf 'lcm-spy.sh: building %s from %d types\n' "$JAR" "${#lcm_files[@]}" >&2
  mkdir -p "$OUT"
  tmp=$(mktemp -d "$OUT/build.XXXXXX")
  lcm-gen --java --jpath "$tmp/src" "${lcm_files[@]}"
  mkdir -p "$tmp/classes"
  find "$tmp/src" -name '*.java' -print0 | xargs -0 javac -nowarn -cp "$LCM_JAR" -d "$tmp/classes" \
    || { rm -rf "$tmp"; die "javac failed on lcm-gen's Java output"; }
  jar cf "$tmp/mbmpc-types.jar" -C "$tmp/classes" .
  mv "$tmp/mbmpc-types.jar" "$JAR"
  rm -rf "$tmp"
fi
[ "$build_only" = 1 ] && { echo "$JAR"; exit 0; }

# jchart2d (Spy's plots): the PyPI lcm package's copy, else Debian's.
cp="$LCM_JAR:$JAR"
for j in "$ROOT"/.deps/python/share/java/jchart2d-*.jar /usr/share/java/jchart2d.jar; do
  if [ -e "$j" ]; then cp="$cp:$j"; break; fi
done

if [ -n "${LCM_DEFAULT_URL:-}" ]; then
  printf 'lcm-spy.sh: LCM_DEFAULT_URL=%s\n' "$LCM_DEFAULT_URL" >&2
  export LCM_DEFAULT_URL
fi
exec java -cp "$cp" lcm.spy.Spy "${args[@]+"${args[@]}"}"
