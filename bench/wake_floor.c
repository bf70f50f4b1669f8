// The machine's floor for the shared-memory batch latency: what waking a sleeping receiver
// costs with no framework at all. N sender processes (Poisson, mean 1 ms each, like the
// transport benchmark's paced actors) copy a 4 KB "batch" (32 transitions) into a shared ring
// and wake one receiver, which copies it out; latency is from just before the sender's copy
// to the receiver holding the data. Two wake-ups: a unix datagram socket (what iceoryx2's
// events use) and a bare futex.
//
//   cc -O2 bench/wake_floor.c -o wake_floor -lm && ./wake_floor SENDERS
//
// Prints one JSON line per wake-up kind (bench/transport.sh runs it beside the Rust bench).
#define _GNU_SOURCE
#include <linux/futex.h>
#include <math.h>
#include <stdatomic.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/mman.h>
#include <sys/prctl.h>
#include <sys/socket.h>
#include <sys/syscall.h>
#include <sys/wait.h>
#include <time.h>
#include <unistd.h>

enum { SLOTS = 64, BYTES = 4096, PER_SENDER = 3000 };

struct ring {
    char data[SLOTS][BYTES];
    _Atomic uint64_t stamp[SLOTS];
    _Atomic uint32_t head, tail, futex_word, waiting;
};

static uint64_t now_ns(void) {
    struct timespec t;
    clock_gettime(CLOCK_REALTIME, &t);
    return (uint64_t)t.tv_sec * 1000000000ull + (uint64_t)t.tv_nsec;
}

static int by_value(const void *a, const void *b) {
    uint64_t x = *(const uint64_t *)a, y = *(const uint64_t *)b;
    return x < y ? -1 : x > y;
}

static void sender(struct ring *r, int sock, int futex, unsigned seed) {
    static char batch[BYTES];
    prctl(PR_SET_TIMERSLACK, 1UL);  // the senders' schedule, not the kernel's, sets arrivals
    srand(seed);
    struct timespec next;
    clock_gettime(CLOCK_MONOTONIC, &next);
    for (int i = 0; i < PER_SENDER; i++) {
        double gap_ns = -log(1.0 - rand() / (RAND_MAX + 1.0)) * 1e6;
        uint64_t ns = (uint64_t)next.tv_nsec + (uint64_t)gap_ns;
        next.tv_sec += (time_t)(ns / 1000000000u);
        next.tv_nsec = (long)(ns % 1000000000u);
        clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &next, NULL);
        uint64_t t0 = now_ns();
        uint32_t slot = atomic_fetch_add(&r->head, 1) % SLOTS;
        memcpy(r->data[slot], batch, BYTES);
        atomic_store(&r->stamp[slot], t0);
        if (futex) {
            atomic_fetch_add(&r->futex_word, 1);
            if (atomic_load(&r->waiting))
                syscall(SYS_futex, &r->futex_word, FUTEX_WAKE, 1, NULL, NULL, 0);
        } else {
            send(sock, "x", 1, MSG_DONTWAIT);
        }
    }
    exit(0);
}

static void run(int senders, int futex) {
    int sv[2];
    if (socketpair(AF_UNIX, SOCK_DGRAM, 0, sv) != 0) exit(1);
    struct ring *r = mmap(NULL, sizeof *r, PROT_READ | PROT_WRITE, MAP_SHARED | MAP_ANONYMOUS, -1, 0);
    if (r == MAP_FAILED) exit(1);
    for (int s = 0; s < senders; s++)
        if (fork() == 0) sender(r, sv[0], futex, (unsigned)s + 1);
    int total = senders * PER_SENDER, n = 0;
    uint64_t *lat = malloc(sizeof(uint64_t) * (size_t)total);
    static char out[BYTES];
    char drain[64];
    while (n < total) {
        uint32_t tail = atomic_load(&r->tail);
        if (tail != atomic_load(&r->head)) {
            uint64_t sent;
            while ((sent = atomic_load(&r->stamp[tail % SLOTS])) == 0) {}  // claimed, being written
            memcpy(out, r->data[tail % SLOTS], BYTES);
            lat[n++] = now_ns() - sent;
            atomic_store(&r->stamp[tail % SLOTS], 0);
            atomic_store(&r->tail, tail + 1);
            continue;
        }
        if (futex) {
            uint32_t seen = atomic_load(&r->futex_word);
            atomic_store(&r->waiting, 1);
            if (atomic_load(&r->tail) == atomic_load(&r->head))
                syscall(SYS_futex, &r->futex_word, FUTEX_WAIT, seen, NULL, NULL, 0);
            atomic_store(&r->waiting, 0);
        } else {
            while (recv(sv[1], drain, sizeof drain, MSG_DONTWAIT) > 0) {}
            if (atomic_load(&r->tail) == atomic_load(&r->head))
                recv(sv[1], drain, 1, MSG_PEEK);  // sleep until a sender's datagram
        }
    }
    while (wait(NULL) > 0) {}
    qsort(lat, (size_t)n, sizeof *lat, by_value);
    printf("{\"bench\":\"wake_floor\",\"wake\":\"%s\",\"senders\":%d,\"bytes\":%d,"
           "\"latency_us\":{\"p50\":%.3f,\"p99\":%.3f,\"max\":%.3f,\"samples\":%d}}\n",
           futex ? "futex" : "unix_datagram", senders, BYTES, lat[n / 2] / 1e3,
           lat[(size_t)(n - 1) * 99 / 100] / 1e3, lat[n - 1] / 1e3, n);
    fflush(stdout);
    free(lat);
    munmap(r, sizeof *r);
    close(sv[0]);
    close(sv[1]);
}

int main(int argc, char **argv) {
    int senders = argc > 1 ? atoi(argv[1]) : 1;
    if (senders < 1 || senders > 16) {
        fprintf(stderr, "usage: wake_floor SENDERS (1..16)\n");
        return 2;
    }
    run(senders, 0);
    run(senders, 1);
    return 0;
}
