# bonecap - plain Make, one file. See README.md.
#   make            build build/bonecap and the libraries
#   make test       install missing packages, build, run the whole suite
#   make bench      solver benchmarks (prints a table and BENCH lines)
#   make run        build and run the main job on the built-in default
#   make fuzz       build libFuzzer targets (clang), see tests/fuzz_*.c
#   make format     clang-format every source (make test runs format-check)

CC      ?= cc
OPT     ?= -O2 -g
CFLAGS  += $(OPT) -std=c11 -Wall -Wextra -Wpedantic -Wstrict-prototypes -Wshadow \
           -Wno-unused-parameter -MMD -MP
CPPFLAGS += -I. -D_DEFAULT_SOURCE -I/usr/include/nifti
LDLIBS_SOLVER = -ljansson -llapacke -llapack -lblas -lm
# File formats: NIfTI (nifticlib, gzip through znzlib/zlib), PNG overlays, XML.
LDLIBS_FORMATS = -lnifti2 -lznz -lz -lpng -lexpat
LDLIBS  = $(LDLIBS_FORMATS) $(LDLIBS_SOLVER)
LDLIBS_SERVER = -luv -lwslay -lhttp_parser -lcrypto -lpthread

B := build

PROTO_SRC   := $(wildcard protocol/*.c)
SOLVER_SRC  := $(wildcard solver/*.c)
CLIENTS_SRC := $(filter-out clients/main.c,$(wildcard clients/*.c))
SERVER_SRC  := $(filter-out server/main.c,$(wildcard server/*.c))
TEST_SRC    := $(wildcard tests/test_*.c)
BENCH_SRC   := $(wildcard bench/bench_*.c)

PROTO_OBJ   := $(PROTO_SRC:%.c=$(B)/%.o)
SOLVER_OBJ  := $(SOLVER_SRC:%.c=$(B)/%.o)
CLIENTS_OBJ := $(CLIENTS_SRC:%.c=$(B)/%.o)
SERVER_OBJ  := $(SERVER_SRC:%.c=$(B)/%.o)
TEST_BIN    := $(TEST_SRC:tests/%.c=$(B)/tests/%)
BENCH_BIN   := $(BENCH_SRC:bench/%.c=$(B)/bench/%)

LIB_PROTO   := $(B)/libbonecap_protocol.a
LIB_SOLVER  := $(B)/libbonecap_solver.a
LIB_CLIENTS := $(B)/libbonecap_clients.a
LIB_SERVER  := $(B)/libbonecap_server.a
LIBS        := $(LIB_SERVER) $(LIB_CLIENTS) $(LIB_SOLVER) $(LIB_PROTO)

.PHONY: all test bench bench-peer bench-accuracy run fuzz clean deps check-data asan tsan soak format format-check
all: $(B)/bonecap $(LIB_PROTO) $(LIB_SOLVER) $(if $(wildcard server/main.c),$(B)/bonecapd)

deps:
	@scripts/deps.sh

$(B)/%.o: %.c
	@mkdir -p $(dir $@)
	$(CC) $(CPPFLAGS) $(CFLAGS) -c $< -o $@

$(LIB_PROTO): $(PROTO_OBJ)
	@mkdir -p $(B)
	$(AR) rcs $@ $^
$(LIB_SOLVER): $(SOLVER_OBJ)
	@mkdir -p $(B)
	$(AR) rcs $@ $^
$(LIB_CLIENTS): $(CLIENTS_OBJ)
	@mkdir -p $(B)
	$(AR) rcs $@ $^
$(LIB_SERVER): $(SERVER_OBJ)
	@mkdir -p $(B)
	$(AR) rcs $@ $^

$(B)/bonecap: $(B)/clients/main.o $(LIBS)
	$(CC) $(CFLAGS) $^ -o $@ $(LDLIBS) $(LDLIBS_SERVER)

$(B)/bonecapd: $(B)/server/main.o $(LIBS)
	$(CC) $(CFLAGS) $^ -o $@ $(LDLIBS) $(LDLIBS_SERVER)

$(B)/tests/%: $(B)/tests/%.o $(LIBS)
	@mkdir -p $(dir $@)
	$(CC) $(CFLAGS) $^ -o $@ $(LDLIBS) $(LDLIBS_SERVER) -lcmocka

$(B)/bench/%: $(B)/bench/%.o $(LIBS)
	@mkdir -p $(dir $@)
	$(CC) $(CFLAGS) $^ -o $@ $(LDLIBS) $(LDLIBS_SERVER) -ldl

# Every test binary runs from the repository root. BONECAP_DATA (default
# ../shared/data) points at the real recordings; tests that need them say so
# and skip when the folder is absent.
test: deps format-check
	@$(MAKE) --no-print-directory all $(TEST_BIN)
	@scripts/run-tests.sh $(TEST_BIN)

# Every C source and header formatted by .clang-format (clang-format 14).
FORMAT_SRC = $(shell find protocol solver server clients tests bench -name '*.[ch]')
format-check:
	@clang-format --dry-run --Werror $(FORMAT_SRC) && echo "format-check: $(words $(FORMAT_SRC)) files formatted"
format:
	clang-format -i $(FORMAT_SRC)

bench: all $(BENCH_BIN)
	@for b in $(BENCH_BIN); do echo "== $$b"; $$b || exit 1; done

# The peer: Simbody's Assembler on the same skeleton and frames (docs/peer.md).
# Calibrates the real session's static trial and synthesises a walk into
# PEER_OUT, then runs bench/peer_simbody.cpp (built without -DNDEBUG: Debian's
# Simbody crashes otherwise). The bonecap side is global mode once solver/
# defines solver_global_solve, local mode before.
PEER_OUT ?= /tmp/bonecap-peer
PEER_BIN := $(B)/bench/peer_simbody
$(PEER_BIN): bench/peer_simbody.cpp $(LIB_SOLVER) $(LIB_PROTO) $(wildcard solver/*.h protocol/*.h)
	@mkdir -p $(dir $@)
	$(CXX) $(OPT) $(patsubst -I%,-isystem %,$(shell pkg-config --cflags-only-I simbody)) -std=c++17 -Wall -Wextra -Wshadow \
	    $(CPPFLAGS) $(if $(shell grep -l "^int solver_global_solve" solver/*.c 2>/dev/null),-DPEER_HAVE_GLOBAL) $< -o $@ \
	    $(LIB_SOLVER) $(LIB_PROTO) $(shell pkg-config --libs simbody) $(LDLIBS_SOLVER) -ldl
bench-peer: deps all $(PEER_BIN)
	@set -e; d=$${BONECAP_DATA:-../shared/data}; mkdir -p $(PEER_OUT); runs=""; \
	if [ -f $$d/c3d/pyCGM/Static_trial.c3d ] && [ -f $$d/c3d/pyCGM/Movement_trial.c3d ]; then \
	    $(B)/bonecap calibrate static $$d/c3d/pyCGM/Static_trial.c3d --quiet -o $(PEER_OUT)/subject.json; \
	    runs="real $(PEER_OUT)/subject.json $$d/c3d/pyCGM/Movement_trial.c3d"; \
	else echo "bench-peer: $$d/c3d/pyCGM absent: synthetic walk only"; fi; \
	$(B)/bonecap synth --model configs/models/pig_fullbody.json --motion walk --seconds 10 \
	    --rate 100 --noise-mm 0.5 --seed 5 --quiet -o $(PEER_OUT)/synth; \
	$(PEER_BIN) $$runs synth_walk configs/models/pig_fullbody.json $(PEER_OUT)/synth/walk.c3d

# Accuracy of the solver modes on synthetic sessions with ground truth and on
# the real Plug-in Gait recordings (docs/accuracy.md). The global+skid mode is
# compiled in when solver/solve.h has solver_new_opts.
$(B)/bench/bench_accuracy.o: CPPFLAGS += $(if $(shell grep -l "solver_new_opts" solver/solve.h 2>/dev/null),-DBENCH_HAVE_SOLVER_OPTS)
bench-accuracy: all $(B)/bench/bench_accuracy
	@$(B)/bench/bench_accuracy

run: deps
	@$(MAKE) --no-print-directory all
	@scripts/run-default.sh

FUZZ_SRC := $(wildcard tests/fuzz_*.c)
fuzz: $(FUZZ_SRC:tests/%.c=$(B)/fuzz/%)
$(B)/fuzz/%: tests/%.c $(PROTO_SRC) $(SOLVER_SRC)
	@mkdir -p $(dir $@)
	clang $(CPPFLAGS) -std=c11 -g -O1 -fsanitize=fuzzer,address,undefined $^ -o $@ $(LDLIBS_FORMATS) $(LDLIBS_SOLVER)
# The HTTP/WebSocket harness includes server/http.c and server/ws.c itself
# (with socket calls replaced), so it takes only their helpers from server/.
$(B)/fuzz/fuzz_http: tests/fuzz_http.c server/metrics.c server/log.c server/config.c $(PROTO_SRC) $(SOLVER_SRC)
	@mkdir -p $(dir $@)
	clang $(CPPFLAGS) -std=c11 -g -O1 -fsanitize=fuzzer,address,undefined $^ -o $@ $(LDLIBS_SERVER) $(LDLIBS_FORMATS) $(LDLIBS_SOLVER)

# bonecapd links the shipped outputs once their constructors exist
# (server/output.h declares them; server/main.c calls those defined).
$(B)/server/main.o: CPPFLAGS += \
	$(if $(shell grep -l '^int srv_http_output_new' server/*.c 2>/dev/null),-DSRV_HAVE_HTTP_OUTPUT) \
	$(if $(shell grep -l '^int srv_udp_output_new' server/*.c 2>/dev/null),-DSRV_HAVE_UDP_OUTPUT)
$(B)/server/main.o: $(shell grep -l '^int srv_\(http\|udp\)_output_new' server/*.c 2>/dev/null)

# The whole suite under AddressSanitizer + UBSan, built into build-asan/.
SAN_OPT = -O1 -g -fno-omit-frame-pointer
asan: deps
	@$(MAKE) --no-print-directory B=build-asan \
	    OPT="$(SAN_OPT) -fsanitize=address,undefined -fno-sanitize-recover=undefined" \
	    all $(TEST_SRC:tests/%.c=build-asan/tests/%)
	@ASAN_OPTIONS=detect_leaks=1:abort_on_error=1 UBSAN_OPTIONS=print_stacktrace=1 \
	    scripts/run-tests.sh $(TEST_SRC:tests/%.c=build-asan/tests/%)

# The ring and pipeline tests (threads, atomics) under ThreadSanitizer.
TSAN_TESTS = test_ring test_pipeline
tsan: deps
	@$(MAKE) --no-print-directory B=build-tsan OPT="$(SAN_OPT) -fsanitize=thread" \
	    build-tsan/bonecapd $(TSAN_TESTS:%=build-tsan/tests/%)
	@TSAN_OPTIONS="halt_on_error=1 second_deadlock_stack=1" \
	    scripts/run-tests.sh $(TSAN_TESTS:%=build-tsan/tests/%)

# RSS of bonecapd over SOAK_S seconds (default 600), sampled every 10 s,
# twice: first bench_e2e's latency phase as a soak (UDP ingest of 4 subjects
# at 250 Hz, 32 WebSocket + 8 UDP subscribers; docs/performance.md), then
# bonecapd --demo at 250 Hz. Each prints BENCH rss_growth_kb (end - after
# warm-up) and fails when it grew by more than SOAK_MAX_KB.
SOAK_S ?= 600
SOAK_MAX_KB ?= 512
soak: all $(B)/bench/bench_e2e
	@BONECAP_SOAK_S=$(SOAK_S) BONECAP_SOAK_MAX_KB=$(SOAK_MAX_KB) $(B)/bench/bench_e2e
	@cfg=$$(mktemp /tmp/bonecapd_soak.XXXXXX); \
	printf '{"demo":{"rate":250},"http":{"port":18080},"udp_out":{"port":18082},"ingest":{"port":18081},"log":{"level":"warn"}}' > $$cfg; \
	$(B)/bonecapd --config $$cfg --demo & pid=$$!; sleep 10; \
	first=$$(awk '/VmRSS/{print $$2}' /proc/$$pid/status); last=$$first; t=10; \
	echo "soak: $(SOAK_S) s, RSS after warm-up $$first kB"; \
	while [ $$t -lt $(SOAK_S) ]; do sleep 10; t=$$((t+10)); \
	    last=$$(awk '/VmRSS/{print $$2}' /proc/$$pid/status) || break; echo "soak: $$t s RSS $$last kB"; done; \
	kill -TERM $$pid; wait $$pid; rc=$$?; rm -f $$cfg; \
	echo "BENCH rss_growth_kb $$((last-first)) kB"; \
	[ $$rc -eq 0 ] && [ $$((last-first)) -le $(SOAK_MAX_KB) ]

clean:
	rm -rf $(B) build-asan build-tsan

-include $(shell find $(B) -name '*.d' 2>/dev/null)
