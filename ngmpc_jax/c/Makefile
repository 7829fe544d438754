# Makefile of an exported NG-CMPC bundle (ngmpc export): the test harness, double and float builds.
#
#   make           both harnesses: ngmpc_harness (double) and ngmpc_harness_float (-DNGMPC_SINGLE)
#   make double    the double-precision harness only
#   make float     the single-precision harness only
#   make test      build both and run them on the gain file's test vectors (exit status 0: all checks hold)
#   make clean
#
# The controller itself is ngmpc_controller.c (+ ngmpc_gains.h, ngmpc_gains.inc) and ngmpc_valves.c;
# main.c and ngmpc_test_vectors.h are the harness only. See docs/deploy.md.
CC ?= cc
CFLAGS ?= -std=c99 -O2 -Wall -Wextra -pedantic
LDLIBS ?= -lm

SRC = main.c ngmpc_controller.c ngmpc_valves.c
HDR = ngmpc_controller.h ngmpc_gains.h ngmpc_gains.inc ngmpc_valves.h ngmpc_test_vectors.h

all: ngmpc_harness ngmpc_harness_float

double: ngmpc_harness

float: ngmpc_harness_float

ngmpc_harness: $(SRC) $(HDR)
	$(CC) $(CFLAGS) -o $@ $(SRC) $(LDLIBS)

ngmpc_harness_float: $(SRC) $(HDR)
	$(CC) $(CFLAGS) -DNGMPC_SINGLE -o $@ $(SRC) $(LDLIBS)

test: ngmpc_harness ngmpc_harness_float
	./ngmpc_harness
	./ngmpc_harness_float

clean:
	rm -f ngmpc_harness ngmpc_harness_float

.PHONY: all double float test clean
