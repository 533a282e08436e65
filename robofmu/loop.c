/*
 * The co-simulation master's hot loop, in C.
 *
 * robofmu/master.py plans a run in Python (the feedthrough schedule, the
 * gauss-seidel order, which calls a step may skip, what to record) and hands
 * the plan to run_steps() as plain arrays. Each communication step is then a
 * sequence of direct calls of the FMUs' fmi2GetReal / fmi2SetReal /
 * fmi2DoStep with no Python in between: the per-call cost of going through
 * ctypes (argument conversion, the GIL round trip) was most of the master's
 * overhead, and a co-simulation step is nothing but such calls.
 *
 * The semantics are those documented in master.py:
 *   jacobi:       every FMU steps [t_k, t_k+H]; then the full schedule
 *                 (gets and sets in topological order of the feedthrough
 *                 graph) resolves the values at t_k+H.
 *   gauss-seidel: for each FMU in order: set its inputs, step, get the
 *                 outputs later FMUs need; then the feedthrough part of the
 *                 schedule, skipping a set whose values equal those the FMU
 *                 received before its step and a get from an FMU that nothing
 *                 was sent to since its post-step get (both change nothing).
 * After every step the value bus must be finite, and every m-th point is
 * recorded.
 *
 * Build: cc -shared -fPIC -O2 -std=c99 (robofmu/native.py does it).
 */
#define _POSIX_C_SOURCE 199309L
#include <math.h>
#include <stddef.h>
#include <time.h>

typedef int (*GetReal)(void *, const unsigned int *, size_t, double *);
typedef int (*SetReal)(void *, const unsigned int *, size_t, const double *);
typedef int (*DoStep)(void *, double, double, int);

enum { KIND_GET = 0, KIND_SET = 1, KIND_DO_STEP = 2 };

/* Keep in sync with the ctypes Structures in robofmu/master.py. */
typedef struct {
    int kind;                /* KIND_GET or KIND_SET */
    int instance;
    void *function;          /* fmi2GetReal or fmi2SetReal */
    void *component;
    const unsigned int *vrs;
    size_t n;
    double *values;          /* get: a view into the bus; set: the values sent */
    const int *slots;        /* set: bus slot of each value */
    /* gauss-seidel feedthrough pass only: */
    int skippable;           /* get: fetched right after the step; set: has a pre-step set */
    const double *previous;  /* set: the values of the FMU's pre-step set */
    const int *previous_index; /* set: index into previous of each value */
} Action;

typedef struct {
    int instance;
    void *do_step;
    void *component;
    Action *inputs;
    int n_inputs;
    Action *outputs;
    int n_outputs;
} GaussSeidelStep;

typedef struct {
    int gauss_seidel;
    int n_instances;
    Action *full;
    int n_full;
    Action *feedthrough;
    int n_feedthrough;
    GaussSeidelStep *order;
    int n_order;
    void **do_step;          /* per instance (jacobi) */
    void **component;
    double *bus;
    int n_bus;
    const int *record_slots;
    int n_record;
    double *data;            /* rows x n_record, row 0 is the initial point */
    int record_every;
    double start;
    double step;
    double *seconds;         /* per instance time in its FMI calls, or NULL */
    int *touched;            /* scratch, n_instances */
    /* filled on failure */
    int failed_instance;
    int failed_kind;         /* KIND_GET, KIND_SET, KIND_DO_STEP, or -1: the bus diverged */
    int failed_status;
    int failed_slot;
    double failed_time;
} Loop;

enum { RUN_OK = 0, RUN_FMI_FAILED = 1, RUN_DIVERGED = 2 };

static double now(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

static int call(Loop *loop, const Action *a)
{
    double started = loop->seconds ? now() : 0.0;
    int status;
    if (a->kind == KIND_GET) {
        status = ((GetReal)a->function)(a->component, a->vrs, a->n, a->values);
    } else {
        size_t j;
        for (j = 0; j < a->n; ++j)
            a->values[j] = loop->bus[a->slots[j]];
        status = ((SetReal)a->function)(a->component, a->vrs, a->n, a->values);
    }
    if (loop->seconds)
        loop->seconds[a->instance] += now() - started;
    return status;
}

static int fail(Loop *loop, int instance, int kind, int status, double time)
{
    loop->failed_instance = instance;
    loop->failed_kind = kind;
    loop->failed_status = status;
    loop->failed_time = time;
    return RUN_FMI_FAILED;
}

static int exchange(Loop *loop, const Action *actions, int n, double time)
{
    int k, status;
    for (k = 0; k < n; ++k) {
        status = call(loop, &actions[k]);
        if (status > 1) /* fmi2Discard, fmi2Error, fmi2Fatal */
            return fail(loop, actions[k].instance, actions[k].kind, status, time);
    }
    return RUN_OK;
}

static int do_step(Loop *loop, int instance, void *function, void *component, double t)
{
    double started = loop->seconds ? now() : 0.0;
    int status = ((DoStep)function)(component, t, loop->step, 1);
    if (loop->seconds)
        loop->seconds[instance] += now() - started;
    return status > 1 ? fail(loop, instance, KIND_DO_STEP, status, t) : RUN_OK;
}

static int feedthrough_after_steps(Loop *loop, double time)
{
    int k, status;
    for (k = 0; k < loop->n_instances; ++k)
        loop->touched[k] = 0;
    for (k = 0; k < loop->n_feedthrough; ++k) {
        const Action *a = &loop->feedthrough[k];
        if (a->kind == KIND_GET) {
            if (a->skippable && !loop->touched[a->instance])
                continue;
        } else {
            if (a->skippable) {
                size_t j;
                for (j = 0; j < a->n; ++j)
                    if (a->previous[a->previous_index[j]] != loop->bus[a->slots[j]])
                        break;
                if (j == a->n)
                    continue;
            }
            loop->touched[a->instance] = 1;
        }
        status = call(loop, a);
        if (status > 1)
            return fail(loop, a->instance, a->kind, status, time);
    }
    return RUN_OK;
}

static int step(Loop *loop, double t)
{
    double t_next = t + loop->step;
    int k, result;
    if (!loop->gauss_seidel) {
        for (k = 0; k < loop->n_instances; ++k)
            if ((result = do_step(loop, k, loop->do_step[k], loop->component[k], t)) != RUN_OK)
                return result;
        return exchange(loop, loop->full, loop->n_full, t_next);
    }
    for (k = 0; k < loop->n_order; ++k) {
        const GaussSeidelStep *g = &loop->order[k];
        if ((result = exchange(loop, g->inputs, g->n_inputs, t)) != RUN_OK)
            return result;
        if ((result = do_step(loop, g->instance, g->do_step, g->component, t)) != RUN_OK)
            return result;
        if ((result = exchange(loop, g->outputs, g->n_outputs, t_next)) != RUN_OK)
            return result;
    }
    return feedthrough_after_steps(loop, t_next);
}

/* The full schedule once: initialisation mode and the first communication point. */
int resolve(Loop *loop, double time)
{
    return exchange(loop, loop->full, loop->n_full, time);
}

/* Steps k_begin .. k_end-1; *rows counts the recorded rows (row 0 is recorded
 * by the caller at initialisation). Returns RUN_OK, RUN_FMI_FAILED or
 * RUN_DIVERGED, with the failed_* fields set. */
int run_steps(Loop *loop, long k_begin, long k_end, long *rows)
{
    long k;
    int j, result;
    for (k = k_begin; k < k_end; ++k) {
        double t = loop->start + (double)k * loop->step;
        double t_next = loop->start + (double)(k + 1) * loop->step;
        if ((result = step(loop, t)) != RUN_OK)
            return result;
        for (j = 0; j < loop->n_bus; ++j) {
            if (!isfinite(loop->bus[j])) {
                loop->failed_kind = -1;
                loop->failed_slot = j;
                loop->failed_time = t_next;
                return RUN_DIVERGED;
            }
        }
        if ((k + 1) % loop->record_every == 0) {
            double *row = loop->data + (*rows) * loop->n_record;
            for (j = 0; j < loop->n_record; ++j)
                row[j] = loop->bus[loop->record_slots[j]];
            ++*rows;
        }
    }
    return RUN_OK;
}
