# bonecap - plain Make, one file. See README.md.
#   make            build build/bonecap and the libraries
#   make test       install missing packages, build, run the whole suite
#   make bench      solver benchmarks (prints a table and BENCH lines)
#   make run        build and run the main job on the built-in default
#   make fuzz       build libFuzzer targets (clang), see tests/fuzz_*.c

CC      ?= cc
OPT     ?= -O2 -g
CFLAGS  += $(OPT) -std=c11 -Wall -Wextra -Wshadow -Wno-unused-parameter -MMD -MP
CPPFLAGS += -I. -D_DEFAULT_SOURCE
LDLIBS_SOLVER = -ljansson -llapacke -llapack -lblas -lm
LDLIBS  = -lexpat $(LDLIBS_SOLVER)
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

.PHONY: all test bench run fuzz clean deps check-data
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
test: deps
	@$(MAKE) --no-print-directory all $(TEST_BIN)
	@scripts/run-tests.sh $(TEST_BIN)

bench: all $(BENCH_BIN)
	@for b in $(BENCH_BIN); do echo "== $$b"; $$b || exit 1; done

run: deps
	@$(MAKE) --no-print-directory all
	@scripts/run-default.sh

FUZZ_SRC := $(wildcard tests/fuzz_*.c)
fuzz: $(FUZZ_SRC:tests/%.c=$(B)/fuzz/%)
$(B)/fuzz/%: tests/%.c $(PROTO_SRC) $(SOLVER_SRC)
	@mkdir -p $(dir $@)
	clang $(CPPFLAGS) -std=c11 -g -O1 -fsanitize=fuzzer,address,undefined $^ -o $@ $(LDLIBS_SOLVER)

clean:
	rm -rf $(B)

-include $(shell find $(B) -name '*.d' 2>/dev/null)
