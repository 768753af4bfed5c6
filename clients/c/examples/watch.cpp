// watch.cpp: the C++17 face of libdejavu, a RAII handle that throws on failure, and the same
// watcher as watch.c (same output lines).
//
//   watch_cpp CONFIG [MAX_CLOSURES]
//
// Build (after `cargo build --release -p dejavu-c`), from the repository root:
//   c++ -std=c++17 -Iclients/c/include clients/c/examples/watch.cpp
//       target/release/libdejavu.a -lutil -lrt -lpthread -ldl -o watch_cpp   (one line)
//
// The `dejavu` namespace below is self-contained: copy it into a SLAM backend (an ORB-SLAM3 or
// VINS-Fusion loop-closing thread, an RTAB-Map plug-in) as it is.
#include <chrono>
#include <climits>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <memory>
#include <optional>
#include <stdexcept>
#include <string>
#include <vector>

#include "dejavu.h"

namespace dejavu {

// A failed call: the status code (DEJAVU_ERR_*) and the library's error text.
class Error : public std::runtime_error {
  public:
    Error(const char *what, int code)
        : std::runtime_error(std::string(what) + ": " + dejavu_status_name(code) + ": " +
                             dejavu_last_error()),
          code_(code) {}
    int code() const { return code_; }

  private:
    int code_;
};

inline int check(const char *what, int rc) {
    if (rc < 0) {
        throw Error(what, rc);
    }
    return rc;
}

// One connection to a running pipeline; closed when it goes out of scope. Movable, not
// copyable; use it on the thread that created it.
class Client {
  public:
    using ms = std::chrono::milliseconds;

    explicit Client(const std::string &config, std::uint32_t flags = 0,
                    const char *name = nullptr) {
        dejavu_client *h = nullptr;
        check("connect", dejavu_connect(config.c_str(), name, flags, &h));
        handle_.reset(h);
    }

    // Sleeps until the mapper publishes something or `timeout` passes; false on SIGINT/SIGTERM
    // (with DEJAVU_CONNECT_HANDLE_SIGNALS).
    bool wait(ms timeout) {
        return check("wait", dejavu_wait(handle_.get(), timeout_ms(timeout))) !=
               DEJAVU_TERMINATED;
    }

    // The oldest closure not yet taken, without waiting.
    std::optional<dejavu_closure> next_closure() {
        dejavu_closure c{};
        if (check("next closure", dejavu_next_closure(handle_.get(), &c)) == DEJAVU_EMPTY) {
            return std::nullopt;
        }
        return c;
    }

    // Best `k` matches of stored frame `seq`, nearest first; `at` receives the map's statistics.
    std::vector<dejavu_match> query_seq(std::uint64_t seq, std::uint32_t k, ms timeout,
                                        dejavu_map_stats *at = nullptr) {
        std::vector<dejavu_match> m(k);
        std::size_t n = 0;
        check("query seq",
              dejavu_query_seq(handle_.get(), seq, k, timeout_ms(timeout), m.data(), &n, at));
        m.resize(n);
        return m;
    }

    // Best `k` matches of a descriptor over the whole map ("where am I?").
    std::vector<dejavu_match> query_descriptor(const std::vector<float> &d, std::uint32_t k,
                                               ms timeout) {
        std::vector<dejavu_match> m(k);
        std::size_t n = 0;
        check("query descriptor",
              dejavu_query_descriptor(handle_.get(), d.data(), d.size(), k, timeout_ms(timeout),
                                      m.data(), &n, nullptr));
        m.resize(n);
        return m;
    }

    // Map statistics and per-stage latencies.
    dejavu_map_stats stats(ms timeout) {
        dejavu_map_stats s{};
        check("stats", dejavu_stats(handle_.get(), timeout_ms(timeout), &s));
        return s;
    }

  private:
    struct Close {
        void operator()(dejavu_client *h) const { dejavu_close(h); }
    };
    static std::uint32_t timeout_ms(ms t) {
        return static_cast<std::uint32_t>(t.count() < 0 ? 0 : t.count());
    }
    std::unique_ptr<dejavu_client, Close> handle_;
};

}  // namespace dejavu

int main(int argc, char **argv) {
    using namespace std::chrono_literals;
    if (argc < 2 || argc > 3) {
        std::fprintf(stderr, "usage: %s CONFIG [MAX_CLOSURES]\n", argv[0]);
        return 2;
    }
    const unsigned long long max = argc == 3 ? std::strtoull(argv[2], nullptr, 10) : ULLONG_MAX;
    try {
        dejavu::Client client(argv[1], DEJAVU_CONNECT_HANDLE_SIGNALS);
        std::printf("connected\n");
        std::fflush(stdout);

        unsigned long long seen = 0;
        std::optional<std::uint64_t> last;
        while (seen < max && client.wait(1s)) {
            while (auto c = client.next_closure()) {
                std::printf("closure %llu -> %llu distance %.6f confidence %.6f status %s\n",
                            static_cast<unsigned long long>(c->query_seq),
                            static_cast<unsigned long long>(c->match_seq),
                            static_cast<double>(c->distance), c->confidence,
                            dejavu_decision_name(c->status));
                last = c->query_seq;
                if (++seen == max) {
                    break;
                }
            }
            std::fflush(stdout);
        }

        if (last) {
            const std::uint32_t k = 3;
            dejavu_map_stats at{};
            auto matches = client.query_seq(*last, k, 5s, &at);
            std::printf("query %llu k %u: %zu matches (map frames %llu last_seq %llu)\n",
                        static_cast<unsigned long long>(*last), k, matches.size(),
                        static_cast<unsigned long long>(at.frames),
                        static_cast<unsigned long long>(at.last_seq));
            for (const auto &m : matches) {
                std::printf("match %llu distance %.6f\n", static_cast<unsigned long long>(m.seq),
                            static_cast<double>(m.distance));
            }
        }

        const auto s = client.stats(5s);
        std::printf("stats frames %llu closures %llu dim %u model %s layer %s\n",
                    static_cast<unsigned long long>(s.frames),
                    static_cast<unsigned long long>(s.closures), s.dim, s.model, s.layer);
        for (std::uint32_t i = 0; i < s.stage_count; ++i) {
            const auto &st = s.stages[i];
            std::printf("stage %s count %llu p50_ms %.3f p99_ms %.3f\n", st.name,
                        static_cast<unsigned long long>(st.count), st.p50_ns / 1e6,
                        st.p99_ns / 1e6);
        }
        std::fflush(stdout);
    } catch (const dejavu::Error &e) {
        std::fprintf(stderr, "watch_cpp: %s\n", e.what());
        return 1;
    }
    return 0;
}
