/* Running n jobs at once: fn(jobs + t * size) for t in [0, n), on the caller and n - 1 other threads.
 *
 * Built with OpenMP (-fopenmp), the jobs run in the process's OpenMP thread team: the same
 * libgomp.so.1 that PyTorch's CPU ops run on (the loader gives both the one already loaded), so
 * our kernels and torch's ops share one set of threads. Threads of our own would have to compete
 * with torch's worker threads, which by default keep spinning for a while after each op waiting
 * for the next: on 2 cores a training step with both took 2.5x as long as with one thread.
 * Without OpenMP, plain pthreads (the spin-wait cost returns unless OMP_WAIT_POLICY=PASSIVE).
 *
 * A job that returns non-NULL reports a failure; par_run returns 1 if any did. Jobs are
 * independent: which thread runs which job does not change any result. size 0: every thread
 * runs the one job (jobs that share out their work themselves, through a counter). */
#ifndef MTLFW_PARALLEL_H
#define MTLFW_PARALLEL_H
#include <pthread.h>
#include <stddef.h>
#ifdef _OPENMP
#include <omp.h>
#endif

static inline int par_run(int n, void *(*fn)(void *), void *jobs, size_t size) {
    int bad = 0;
    if (n <= 1) return fn(jobs) != NULL;
#ifdef _OPENMP
#pragma omp parallel for num_threads(n) schedule(static, 1) reduction(| : bad)
    for (int t = 0; t < n; ++t) bad |= fn((char *)jobs + (size_t)t * size) != NULL;
#else
    enum { MAXT = 256 };
    pthread_t th[MAXT];
    int ok[MAXT] = {0};
    for (int t = 1; t < n && t < MAXT; ++t) ok[t] = pthread_create(&th[t], NULL, fn, (char *)jobs + (size_t)t * size) == 0;
    bad |= fn(jobs) != NULL;
    for (int t = 1; t < n; ++t) {
        void *rc = NULL;
        if (t < MAXT && ok[t]) pthread_join(th[t], &rc);
        else rc = fn((char *)jobs + (size_t)t * size);  /* no thread (or past MAXT): run it here */
        bad |= rc != NULL;
    }
#endif
    return bad;
}

#endif
