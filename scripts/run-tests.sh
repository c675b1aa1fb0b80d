#!/bin/sh
# Runs each test binary given, from the repository root, each under a time
# limit (TEST_TIMEOUT seconds, default 300); stops at the first failure.
set -u
limit=${TEST_TIMEOUT:-300}
for t in "$@"; do
    echo "== $t"
    if ! timeout -k 10 "$limit" "$t"; then
        echo "FAILED: $t" >&2
        exit 1
    fi
done
echo "all test suites passed"
