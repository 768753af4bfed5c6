/*
 * watch.c: a C SLAM backend's view of a running dejavu pipeline, on libdejavu.
 *
 *   watch CONFIG [MAX_CLOSURES]
 *
 * Connects with the pipeline's config file, prints each loop closure as it arrives, and after
 * MAX_CLOSURES closures (or Ctrl-C) asks the map for the best matches of the last closure's frame
 * and prints the map statistics with the stage latencies. One line per event on stdout:
 *
 *   connected
 *   closure Q -> M distance D confidence C status S
 *   query Q k K: N matches (map frames F last_seq L)
 *   match SEQ distance D
 *   stats frames F closures C dim D model M layer L
 *   stage NAME count N p50_ms X p99_ms Y
 *
 * Build (after `cargo build --release -p dejavu-c`), from the repository root:
 *   cc -std=c11 -Iclients/c/include clients/c/examples/watch.c \
 *      -Ltarget/release -ldejavu -Wl,-rpath,$PWD/target/release -o watch
 */
#include <stdio.h>
#include <stdlib.h>

#include "dejavu.h"

enum { QUERY_K = 3, WAIT_MS = 1000, QUERY_TIMEOUT_MS = 5000 };

/* Prints the failed call's status and the library's error text; returns the exit status. */
static int fail(const char *what, int rc) {
    fprintf(stderr, "watch: %s: %s: %s\n", what, dejavu_status_name(rc), dejavu_last_error());
    return 1;
}

int main(int argc, char **argv) {
    if (argc < 2 || argc > 3) {
        fprintf(stderr, "usage: %s CONFIG [MAX_CLOSURES]\n", argv[0]);
        return 2;
    }
    unsigned long long max = argc == 3 ? strtoull(argv[2], NULL, 10) : 0; /* 0: until Ctrl-C */

    dejavu_client *client = NULL;
    int rc = dejavu_connect(argv[1], NULL, DEJAVU_CONNECT_HANDLE_SIGNALS, &client);
    if (rc != DEJAVU_OK) {
        return fail("connect", rc);
    }
    printf("connected\n");
    fflush(stdout);

    unsigned long long seen = 0;
    uint64_t last = DEJAVU_NO_SEQ;
    while (max == 0 || seen < max) {
        rc = dejavu_wait(client, WAIT_MS);
        if (rc == DEJAVU_TERMINATED) {
            break;
        }
        if (rc != DEJAVU_OK) {
            dejavu_close(client);
            return fail("wait", rc);
        }
        dejavu_closure c;
        while ((max == 0 || seen < max) && (rc = dejavu_next_closure(client, &c)) == DEJAVU_OK) {
            printf("closure %llu -> %llu distance %.6f confidence %.6f status %s\n",
                   (unsigned long long)c.query_seq, (unsigned long long)c.match_seq,
                   (double)c.distance, c.confidence, dejavu_decision_name(c.status));
            last = c.query_seq;
            seen++;
        }
        fflush(stdout);
        if (rc < 0) {
            dejavu_close(client);
            return fail("next closure", rc);
        }
    }

    if (last != DEJAVU_NO_SEQ) {
        dejavu_match matches[QUERY_K];
        size_t n = 0;
        dejavu_map_stats at;
        rc = dejavu_query_seq(client, last, QUERY_K, QUERY_TIMEOUT_MS, matches, &n, &at);
        if (rc != DEJAVU_OK) {
            dejavu_close(client);
            return fail("query seq", rc);
        }
        printf("query %llu k %d: %zu matches (map frames %llu last_seq %llu)\n",
               (unsigned long long)last, QUERY_K, n, (unsigned long long)at.frames,
               (unsigned long long)at.last_seq);
        for (size_t i = 0; i < n; i++) {
            printf("match %llu distance %.6f\n", (unsigned long long)matches[i].seq,
                   (double)matches[i].distance);
        }
    }

    dejavu_map_stats s;
    rc = dejavu_stats(client, QUERY_TIMEOUT_MS, &s);
    if (rc != DEJAVU_OK) {
        dejavu_close(client);
        return fail("stats", rc);
    }
    printf("stats frames %llu closures %llu dim %u model %s layer %s\n",
           (unsigned long long)s.frames, (unsigned long long)s.closures, s.dim, s.model, s.layer);
    for (uint32_t i = 0; i < s.stage_count; i++) {
        printf("stage %s count %llu p50_ms %.3f p99_ms %.3f\n", s.stages[i].name,
               (unsigned long long)s.stages[i].count, s.stages[i].p50_ns / 1e6,
               s.stages[i].p99_ns / 1e6);
    }
    fflush(stdout);
    dejavu_close(client);
    return 0;
}
