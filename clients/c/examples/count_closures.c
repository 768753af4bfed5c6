/*
 * count_closures.c: the C client's delivery benchmark (scripts/bench-c-client.sh).
 *
 *   count_closures CONFIG COUNT [IDLE_MS]
 *
 * Receives closures with query_seq 0..COUNT-1 (clients/client/examples/closure_publisher.rs
 * publishes them at a fixed rate) until the last one arrives or none came for IDLE_MS
 * (default 2000) after the first (or in the first 30 s), then prints what was received, what was missed and the
 * delivery latency (publisher's send stamp to this program taking the closure, CLOCK_MONOTONIC
 * on both sides). Prints "connected" once subscribed, so that a script starts the publisher
 * only then.
 */
#define _POSIX_C_SOURCE 200809L
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <time.h>

#include "dejavu.h"

static uint64_t now_ns(void) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (uint64_t)t.tv_sec * 1000000000ull + (uint64_t)t.tv_nsec;
}

static int cmp_u64(const void *a, const void *b) {
    uint64_t x = *(const uint64_t *)a, y = *(const uint64_t *)b;
    return (x > y) - (x < y);
}

static int fail(const char *what, int rc) {
    fprintf(stderr, "count_closures: %s: %s: %s\n", what, dejavu_status_name(rc),
            dejavu_last_error());
    return 1;
}

int main(int argc, char **argv) {
    if (argc < 3 || argc > 4) {
        fprintf(stderr, "usage: %s CONFIG COUNT [IDLE_MS]\n", argv[0]);
        return 2;
    }
    uint64_t count = strtoull(argv[2], NULL, 10);
    uint64_t idle_ns = (argc == 4 ? strtoull(argv[3], NULL, 10) : 2000) * 1000000ull;
    if (count == 0) {
        fprintf(stderr, "count_closures: COUNT must be positive\n");
        return 2;
    }
    unsigned char *seen = calloc(count, 1);
    uint64_t *latency = calloc(count, sizeof *latency);
    if (seen == NULL || latency == NULL) {
        fprintf(stderr, "count_closures: out of memory for %llu closures\n",
                (unsigned long long)count);
        return 1;
    }

    dejavu_client *client = NULL;
    int rc = dejavu_connect(argv[1], NULL, DEJAVU_CONNECT_HANDLE_SIGNALS, &client);
    if (rc != DEJAVU_OK) {
        return fail("connect", rc);
    }
    printf("connected\n");
    fflush(stdout);

    uint64_t received = 0, duplicates = 0, out_of_range = 0, reordered = 0, wakeups = 0;
    uint64_t first_ns = 0, last_ns = 0, next_expected = 0;
    const uint64_t start_ns = now_ns();
    int done = 0;
    while (!done) {
        rc = dejavu_wait(client, 100);
        if (rc == DEJAVU_TERMINATED) {
            break;
        }
        if (rc != DEJAVU_OK) {
            dejavu_close(client);
            return fail("wait", rc);
        }
        wakeups++;
        dejavu_closure c;
        while ((rc = dejavu_next_closure(client, &c)) == DEJAVU_OK) {
            uint64_t t = now_ns();
            if (first_ns == 0) {
                first_ns = t;
            }
            last_ns = t;
            if (c.query_seq >= count) {
                out_of_range++;
                continue;
            }
            if (seen[c.query_seq]) {
                duplicates++;
                continue;
            }
            if (c.query_seq < next_expected) {
                reordered++;
            }
            next_expected = c.query_seq + 1;
            seen[c.query_seq] = 1;
            latency[received++] = t > c.sent_ns ? t - c.sent_ns : 0;
            if (c.query_seq == count - 1) {
                done = 1;
            }
        }
        if (rc < 0) {
            dejavu_close(client);
            return fail("next closure", rc);
        }
        if (first_ns != 0 ? now_ns() - last_ns > idle_ns : now_ns() - start_ns > 30000000000ull) {
            break;
        }
    }
    dejavu_close(client);

    qsort(latency, received, sizeof *latency, cmp_u64);
#define PCT(p) (received ? latency[(received - 1) * (p) / 100] / 1e3 : 0.0)
    double secs = (last_ns - first_ns) / 1e9;
    printf("received %llu of %llu closures (%.3f %%), missed %llu, duplicates %llu, reordered "
           "%llu, out of range %llu\n",
           (unsigned long long)received, (unsigned long long)count, 100.0 * received / count,
           (unsigned long long)(count - received), (unsigned long long)duplicates,
           (unsigned long long)reordered, (unsigned long long)out_of_range);
    printf("over %.3f s (%.1f closures/s), %llu wake-ups; latency p50 %.1f us p99 %.1f us max "
           "%.1f us\n",
           secs, secs > 0 ? received / secs : 0.0, (unsigned long long)wakeups, PCT(50), PCT(99),
           received ? latency[received - 1] / 1e3 : 0.0);
    free(seen);
    free(latency);
    return received == count ? 0 : 3;
}
