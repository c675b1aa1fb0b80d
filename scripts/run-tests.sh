#!/bin/sh
# Runs each test binary given, from the repository root; fails if any fails.
set -u
fail=0
for t in "$@"; do
    echo "== $t"
    if ! "$t"; then
        echo "FAILED: $t" >&2
        fail=1
    fi
done
[ "$fail" = 0 ] && echo "all test suites passed"
exit $fail
