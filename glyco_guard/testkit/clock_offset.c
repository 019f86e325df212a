/* LD_PRELOAD shim: this process's wall clock (CLOCK_REALTIME, gettimeofday, time) runs
 * GG_CLOCK_OFFSET_S seconds ahead (negative: behind); the steady clock is untouched.
 * Why: to test a second host whose clock is off without touching the machine's clock
 * (test_multihost, bench/multihost.py). Built by glyco_guard.testkit.netlab.clock_offset_library().
 *
 * A host whose clock is off has a kernel that agrees with it; this process's kernel does not.
 * So every call that hands the kernel an absolute CLOCK_REALTIME deadline, computed from the
 * shifted clock, gets it shifted back: pthread_cond_timedwait (condition variables on the
 * realtime clock, the default; std::condition_variable's system_clock waits), sem_timedwait,
 * pthread_mutex_timedlock and clock_nanosleep(CLOCK_REALTIME, TIMER_ABSTIME). Without that a
 * wait meant to last 100 ms lasts the offset (measured: a Fast DDS participant under a +1 h
 * clock delivered nothing and was dropped by its peers after its 20 s lease). */
#define _GNU_SOURCE
#include <dlfcn.h>
#include <pthread.h>
#include <semaphore.h>
#include <stdlib.h>
#include <sys/time.h>
#include <time.h>

static long long offset_ns;
static int (*real_clock_gettime)(clockid_t, struct timespec *);

static void *next(const char *name) { return dlsym(RTLD_NEXT, name); }

__attribute__((constructor)) static void gg_init(void) {
    const char *s = getenv("GG_CLOCK_OFFSET_S");
    offset_ns = s ? (long long)(atof(s) * 1e9) : 0;
    real_clock_gettime = next("clock_gettime");
}

static void shift_by(struct timespec *ts, long long ns_offset) {
    long long ns = (long long)ts->tv_sec * 1000000000LL + ts->tv_nsec + ns_offset;
    ts->tv_sec = ns / 1000000000LL;
    ts->tv_nsec = ns % 1000000000LL;
    if (ts->tv_nsec < 0) { ts->tv_nsec += 1000000000LL; ts->tv_sec -= 1; }
}

static const struct timespec *unshift(const struct timespec *abstime, struct timespec *buf) {
    if (!abstime) return abstime;
    *buf = *abstime;
    shift_by(buf, -offset_ns);
    return buf;
}

int clock_gettime(clockid_t c, struct timespec *ts) {
    if (!real_clock_gettime) real_clock_gettime = next("clock_gettime");
    int r = real_clock_gettime(c, ts);
    if (r == 0 && (c == CLOCK_REALTIME || c == CLOCK_REALTIME_COARSE)) shift_by(ts, offset_ns);
    return r;
}

int gettimeofday(struct timeval *tv, void *tz) {
    struct timespec ts;
    (void)tz;
    int r = clock_gettime(CLOCK_REALTIME, &ts);
    if (r == 0 && tv) { tv->tv_sec = ts.tv_sec; tv->tv_usec = ts.tv_nsec / 1000; }
    return r;
}

time_t time(time_t *t) {
    struct timespec ts;
    clock_gettime(CLOCK_REALTIME, &ts);
    if (t) *t = ts.tv_sec;
    return ts.tv_sec;
}

/* glibc keeps a condition variable's clock in its own flags (__wrefs bit 1, set by
 * pthread_cond_init from a CLOCK_MONOTONIC attribute; what its pthread_cond_timedwait reads):
 * only a realtime one gets its deadline shifted back. */
#define GG_COND_CLOCK_MONOTONIC 2u

static int is_mono(const pthread_cond_t *cond) {
    return (__atomic_load_n(&cond->__data.__wrefs, __ATOMIC_RELAXED) & GG_COND_CLOCK_MONOTONIC) != 0;
}

int pthread_cond_timedwait(pthread_cond_t *cond, pthread_mutex_t *m, const struct timespec *abstime) {
    static int (*real)(pthread_cond_t *, pthread_mutex_t *, const struct timespec *);
    if (!real) real = next("pthread_cond_timedwait");
    struct timespec buf;
    return real(cond, m, is_mono(cond) ? abstime : unshift(abstime, &buf));
}

int sem_timedwait(sem_t *sem, const struct timespec *abstime) {
    static int (*real)(sem_t *, const struct timespec *);
    if (!real) real = next("sem_timedwait");
    struct timespec buf;
    return real(sem, unshift(abstime, &buf));
}

int pthread_mutex_timedlock(pthread_mutex_t *m, const struct timespec *abstime) {
    static int (*real)(pthread_mutex_t *, const struct timespec *);
    if (!real) real = next("pthread_mutex_timedlock");
    struct timespec buf;
    return real(m, unshift(abstime, &buf));
}

int clock_nanosleep(clockid_t c, int flags, const struct timespec *req, struct timespec *rem) {
    static int (*real)(clockid_t, int, const struct timespec *, struct timespec *);
    if (!real) real = next("clock_nanosleep");
    struct timespec buf;
    if ((flags & TIMER_ABSTIME) && (c == CLOCK_REALTIME || c == CLOCK_REALTIME_COARSE))
        req = unshift(req, &buf);
    return real(c, flags, req, rem);
}
