/*
 * The C executor of a call plan (robofmu/cosim/plan.py): the fast path.
 *
 * A coupling algorithm (robofmu/cosim/coupling.py) states a co-simulation as a
 * CallPlan: lists of actions (get outputs into slots of one value bus, set
 * inputs from bus slots, step an FMU, copy bus slots) for the initialisation,
 * for one communication step and for a recorded point. robofmu/cosim/loops/
 * python_loop.py executes a plan with plain Python (the reference); this file
 * executes the same plan with direct calls of the FMUs' fmi2GetReal /
 * fmi2SetReal / fmi2DoStep and no Python in between, which is what makes the
 * master's own share of a step small. c_loop.py turns the plan into the
 * structs below; both executors give bit-identical results.
 *
 * The rules, identical in python_loop.py:
 *   - time: at step k, t = start + k H; with CLOCK_NANOSECONDS (libcosim's
 *     arithmetic) t and t + H are rounded to whole nanoseconds and the step
 *     size passed is their difference. Actions before the step's first
 *     DO_STEP happen at t, the others at t + H (for failure messages).
 *   - SKIP_UNCHANGED_INPUTS (a set): skipped when every value equals the value
 *     last sent to that input (the plan's memory `sent`, written by every set).
 *   - SKIP_FRESH_OUTPUTS (a get): skipped when every slot was got after the
 *     instance's last executed set or step (`generation` per instance, `got`
 *     per slot).
 *   The memories are kept only when some action of the plan reads them (`track`).
 *   - rates: in the step and record phases an action with every > 1 runs only
 *     at base steps k with k % every == at; its DO_STEP steps over its own
 *     step, from t_{k - at} for every base steps (window(); the others pass),
 *     and its SET_REAL_INPUT_DERIVATIVES divides by that step's size.
 *   - after every step the whole bus must be finite; at every record_every-th
 *     step the record actions run, the bus is checked again and the record
 *     slots are copied into the next row of data.
 *   - SET_REAL_INPUT_DERIVATIVES: value j = (sum over m of weights[m] *
 *     bus[slots[j * width + m]], from 0.0 in the order of m) / h^power, every
 *     value of derivative `order`; the values last sent to its inputs are
 *     forgotten (NAN), as the FMU may move them over the step.
 *   - GET_REAL_OUTPUT_DERIVATIVES: straight into the bus, like GET_REAL.
 *   - the other FMI types: GET_/SET_INTEGER (Integer, Enumeration), _BOOLEAN,
 *     _STRING go through `buffer` (n fmi2Integer, fmi2Boolean or fmi2String) and
 *     convert to and from the bus: an Integer is itself as a double, a Boolean
 *     0.0 or 1.0 (a set sends fmi2True for anything but 0.0), a String the index
 *     of its text in the string table (`strings`: 0 is "", new texts appended
 *     in the order got; python_loop.py numbers them alike).
 *   - a DO_STEP that returns fmi2Discard while fmi2GetBooleanStatus(fmi2Terminated)
 *     says true is the FMU asking to stop: the rest of the step runs without
 *     that instance's sets, steps and derivative calls, the point t + H is
 *     recorded and the run returns RUN_STOPPED with failed_instance / failed_time set.
 * Action kinds this file does not know fail with RUN_UNSUPPORTED, never silently.
 *
 * Build: cc -shared -fPIC -O2 -std=c99 (robofmu/build/native.py does it).
 */
#define _POSIX_C_SOURCE 199309L
#include <math.h>
#include <stddef.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

typedef int (*GetReal)(void *, const unsigned int *, size_t, double *);
typedef int (*SetReal)(void *, const unsigned int *, size_t, const double *);
typedef int (*GetInts)(void *, const unsigned int *, size_t, int *);        /* fmi2GetInteger, fmi2GetBoolean */
typedef int (*SetInts)(void *, const unsigned int *, size_t, const int *);  /* fmi2SetInteger, fmi2SetBoolean */
typedef int (*GetStrings)(void *, const unsigned int *, size_t, const char **);
typedef int (*SetStrings)(void *, const unsigned int *, size_t, const char *const *);
typedef int (*DoStep)(void *, double, double, int);
typedef int (*SetDerivatives)(void *, const unsigned int *, size_t, const int *, const double *);
typedef int (*GetDerivatives)(void *, const unsigned int *, size_t, const int *, double *);
typedef int (*GetBooleanStatus)(void *, int, int *);

enum { KIND_GET_REAL = 0, KIND_SET_REAL = 1, KIND_DO_STEP = 2, KIND_COPY = 3,
       KIND_SET_REAL_INPUT_DERIVATIVES = 4, KIND_GET_REAL_OUTPUT_DERIVATIVES = 5,
       KIND_GET_INTEGER = 6, KIND_SET_INTEGER = 7, KIND_GET_BOOLEAN = 8, KIND_SET_BOOLEAN = 9,
       KIND_GET_STRING = 10, KIND_SET_STRING = 11 };
enum { SKIP_NEVER = 0, SKIP_UNCHANGED_INPUTS = 1, SKIP_FRESH_OUTPUTS = 2 };
enum { CLOCK_NOMINAL = 0, CLOCK_NANOSECONDS = 1 };
enum { TRACK_SENT = 1, TRACK_GOT = 2 };  /* memories kept only when some action's skip rule reads them */
enum { RUN_OK = 0, RUN_FMI_FAILED = 1, RUN_DIVERGED = 2, RUN_UNSUPPORTED = 3, RUN_STOPPED = 4,
       RUN_NO_MEMORY = 5 };
enum { FMI2_DISCARD = 2, FMI2_TERMINATED = 3 };  /* fmi2Status, fmi2StatusKind values */

/* The string table: id -> text (owned copies; id 0 is ""), found by text through an open
 * addressing hash table of ids + 1 (0: empty). */
typedef struct {
    char **texts;
    size_t n, capacity;
    size_t *slots;
    size_t n_slots;          /* a power of two, kept at least twice n */
} Strings;

/* Keep in sync with the ctypes Structures in c_loop.py (tests/test_loops.py checks the layout). */
typedef struct {
    int kind;
    int instance;            /* -1 for COPY */
    void *function;          /* fmi2GetReal, fmi2SetReal or fmi2DoStep */
    void *component;
    const unsigned int *vrs;
    size_t n;                /* values (get, set) or slots (copy) */
    double *values;          /* GET_REAL: the bus at the first slot; SET_REAL: the values sent */
    const int *slots;        /* GET_REAL: written; SET_REAL, COPY: read */
    const int *targets;      /* COPY: written */
    int skip;
    const int *inputs;       /* the sets (and SET_REAL_INPUT_DERIVATIVES): index of each value in `sent` */
    const int *orders;       /* derivative kinds: the order of each value (all the same) */
    const double *weights;   /* SET_REAL_INPUT_DERIVATIVES: the stencil, `width` weights */
    int width;
    int power;               /* SET_REAL_INPUT_DERIVATIVES: the stencil divided by h^power */
    void *buffer;            /* the other types' gets and sets: n fmi2Integer / fmi2Boolean / fmi2String */
    void *status_function;   /* DO_STEP: fmi2GetBooleanStatus, or NULL */
    int every;               /* rates: in the step and record phases the action runs at base */
    int at;                  /* steps k with k % every == at (every 1: always) */
    const int *ends;         /* SET_REAL_INPUT_DERIVATIVES: per value the slot the input ends */
    int n_ends;              /* at, remembered as sent (-1: forgotten); n_ends 0: all forgotten */
} Action;

typedef struct {
    const Action *actions;
    int n;
} Actions;

typedef struct {
    Actions step;
    Actions record;
    double *bus;
    int n_bus;
    const int *record_slots;
    int n_record;
    double *data;            /* rows x n_record */
    int record_every;
    double start;
    double step_size;
    int clock;
    int n_instances;
    double *seconds;         /* per instance: time in its FMI calls, or NULL (not profiling) */
    double *master_seconds;  /* the loop's own time between those calls, or NULL */
    double mark;             /* profiling: when the last FMI call ended */
    long *generation;        /* per instance */
    long *got;               /* per slot */
    double *sent;            /* per input */
    int track;               /* TRACK_SENT | TRACK_GOT: what the plan's skip rules need kept */
    Strings *strings;        /* the string table, or NULL (no String actions) */
    int *stopped;            /* per instance: asked to stop in this step */
    int stopping;            /* some instance asked to stop in this step */
    /* filled on failure */
    int failed_instance;
    int failed_kind;         /* the action's kind, or -1: the bus diverged */
    int failed_status;
    int failed_slot;
    double failed_time;
} Loop;

static double now(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

/* Profiling: the time of an FMI call goes to its instance, the time since the
 * previous call to the master (the loop's own measurement, not a remainder). */
static double call_started(Loop *loop)
{
    double started = now();
    *loop->master_seconds += started - loop->mark;
    return started;
}

static void call_ended(Loop *loop, int instance, double started)
{
    loop->mark = now();
    loop->seconds[instance] += loop->mark - started;
}

static int fail(Loop *loop, const Action *a, int status, double time)
{
    loop->failed_instance = a->instance;
    loop->failed_kind = a->kind;
    loop->failed_status = status;
    loop->failed_time = time;
    return status == -2 ? RUN_NO_MEMORY : status < 0 ? RUN_UNSUPPORTED : RUN_FMI_FAILED;
}

/* ------------------------------------------------------------ the string table */
static size_t hash(const char *text)
{
    uint64_t h = 1469598103934665603ULL;    /* FNV-1a */
    for (; *text; ++text)
        h = (h ^ (unsigned char)*text) * 1099511628211ULL;
    return (size_t)h;
}

static int strings_grow(Strings *s)
{
    size_t k, n_slots = s->n_slots ? 2 * s->n_slots : 64, *slots = calloc(n_slots, sizeof *slots);
    if (!slots)
        return 0;
    for (k = 0; k < s->n; ++k) {
        size_t at = hash(s->texts[k]) & (n_slots - 1);
        while (slots[at])
            at = (at + 1) & (n_slots - 1);
        slots[at] = k + 1;
    }
    free(s->slots);
    s->slots = slots;
    s->n_slots = n_slots;
    return 1;
}

/* The id of `text` (added when new), or -1 when memory runs out. NULL is "". */
static long strings_id(Strings *s, const char *text)
{
    size_t at, length;
    char *copy;
    if (!text)
        text = "";
    if (2 * (s->n + 1) > s->n_slots && !strings_grow(s))
        return -1;
    for (at = hash(text) & (s->n_slots - 1); s->slots[at]; at = (at + 1) & (s->n_slots - 1))
        if (strcmp(s->texts[s->slots[at] - 1], text) == 0)
            return (long)(s->slots[at] - 1);
    if (s->n == s->capacity) {
        size_t capacity = s->capacity ? 2 * s->capacity : 16;
        char **texts = realloc(s->texts, capacity * sizeof *texts);
        if (!texts)
            return -1;
        s->texts = texts;
        s->capacity = capacity;
    }
    length = strlen(text) + 1;
    if (!(copy = malloc(length)))
        return -1;
    memcpy(copy, text, length);
    s->texts[s->n] = copy;
    s->slots[at] = s->n + 1;
    return (long)s->n++;
}

Strings *robofmu_strings_new(void)
{
    Strings *s = calloc(1, sizeof *s);
    if (s && strings_id(s, "") != 0) {
        free(s);
        return NULL;
    }
    return s;
}

void robofmu_strings_free(Strings *s)
{
    size_t k;
    if (!s)
        return;
    for (k = 0; k < s->n; ++k)
        free(s->texts[k]);
    free(s->texts);
    free(s->slots);
    free(s);
}

long robofmu_strings_count(const Strings *s)
{
    return (long)s->n;
}

const char *robofmu_strings_text(const Strings *s, long id)
{
    return id >= 0 && (size_t)id < s->n ? s->texts[id] : NULL;
}

/* ------------------------------------------------------------ the actions */
static int is_get(int kind)
{
    return kind == KIND_GET_REAL || kind == KIND_GET_INTEGER || kind == KIND_GET_BOOLEAN || kind == KIND_GET_STRING;
}

static void got(Loop *loop, const Action *a)
{
    size_t j;
    if (loop->track & TRACK_GOT)
        for (j = 0; j < a->n; ++j)
            loop->got[a->slots[j]] = loop->generation[a->instance];
}

static void sent(Loop *loop, const Action *a)
{
    size_t j;
    if (loop->track & TRACK_SENT)
        for (j = 0; j < a->n; ++j)
            loop->sent[a->inputs[j]] = loop->bus[a->slots[j]];
}

static void changed(Loop *loop, const Action *a)
{
    if (loop->track & TRACK_GOT)
        ++loop->generation[a->instance];
}

static int skipped(const Loop *loop, const Action *a)
{
    size_t j;
    if (a->skip == SKIP_UNCHANGED_INPUTS) {
        for (j = 0; j < a->n; ++j)
            if (loop->sent[a->inputs[j]] != loop->bus[a->slots[j]])
                return 0;
        return 1;
    }
    if (a->skip == SKIP_FRESH_OUTPUTS) {
        for (j = 0; j < a->n; ++j)
            if (loop->got[a->slots[j]] != loop->generation[a->instance])
                return 0;
        return 1;
    }
    return 0;
}

/* One action: a DO_STEP over [t, t + h]; for the others t is the time of a failure. */
static int act(Loop *loop, const Action *a, double t, double h)
{
    double started = 0.0;
    int status;
    size_t j;
    if (a->kind == KIND_COPY) {
        for (j = 0; j < a->n; ++j)
            loop->bus[a->targets[j]] = loop->bus[a->slots[j]];
        return RUN_OK;
    }
    if (loop->stopping && loop->stopped[a->instance] && !is_get(a->kind))
        return RUN_OK;       /* asked to stop: FMI 2.0 allows only gets now */
    if (a->skip != SKIP_NEVER && skipped(loop, a))
        return RUN_OK;
    if (loop->seconds)
        started = call_started(loop);
    switch (a->kind) {
    case KIND_GET_REAL:
        status = ((GetReal)a->function)(a->component, a->vrs, a->n, a->values);
        got(loop, a);
        break;
    case KIND_SET_REAL:
        for (j = 0; j < a->n; ++j)
            a->values[j] = loop->bus[a->slots[j]];
        sent(loop, a);
        status = ((SetReal)a->function)(a->component, a->vrs, a->n, a->values);
        changed(loop, a);
        break;
    case KIND_DO_STEP:
        status = ((DoStep)a->function)(a->component, t, h, 1);
        if (status == FMI2_DISCARD && a->status_function) {
            int terminated = 0;
            if (((GetBooleanStatus)a->status_function)(a->component, FMI2_TERMINATED, &terminated) <= 1
                    && terminated) {
                loop->stopped[a->instance] = 1;
                if (!loop->stopping) {
                    loop->stopping = 1;
                    loop->failed_instance = a->instance;
                }
                status = 0;
            }
        }
        changed(loop, a);
        break;
    case KIND_SET_REAL_INPUT_DERIVATIVES: {
        double scale = a->power == 0 ? 1.0 : a->power == 1 ? h : h * h;
        int m;
        for (j = 0; j < a->n; ++j) {
            double total = 0.0;
            for (m = 0; m < a->width; ++m)
                total += a->weights[m] * loop->bus[a->slots[j * (size_t)a->width + m]];
            a->values[j] = total / scale;
        }
        if (loop->track & TRACK_SENT)
            for (j = 0; j < a->n; ++j)
                loop->sent[a->inputs[j]] = a->n_ends && a->ends[j] >= 0 ? loop->bus[a->ends[j]] : NAN;
        status = ((SetDerivatives)a->function)(a->component, a->vrs, a->n, a->orders, a->values);
        changed(loop, a);
        break;
    }
    case KIND_GET_REAL_OUTPUT_DERIVATIVES:
        status = ((GetDerivatives)a->function)(a->component, a->vrs, a->n, a->orders, a->values);
        break;
    case KIND_GET_INTEGER:
    case KIND_GET_BOOLEAN: {
        int *ints = (int *)a->buffer;
        status = ((GetInts)a->function)(a->component, a->vrs, a->n, ints);
        for (j = 0; j < a->n; ++j)
            loop->bus[a->slots[j]] = a->kind == KIND_GET_INTEGER ? (double)ints[j] : ints[j] ? 1.0 : 0.0;
        got(loop, a);
        break;
    }
    case KIND_SET_INTEGER:
    case KIND_SET_BOOLEAN: {
        int *ints = (int *)a->buffer;
        for (j = 0; j < a->n; ++j)
            ints[j] = a->kind == KIND_SET_INTEGER ? (int)loop->bus[a->slots[j]] : loop->bus[a->slots[j]] != 0.0;
        sent(loop, a);
        status = ((SetInts)a->function)(a->component, a->vrs, a->n, ints);
        changed(loop, a);
        break;
    }
    case KIND_GET_STRING: {
        const char **texts = (const char **)a->buffer;
        status = ((GetStrings)a->function)(a->component, a->vrs, a->n, texts);
        if (status <= 1) {   /* the texts are valid only when the call succeeded */
            for (j = 0; j < a->n; ++j) {
                long id = strings_id(loop->strings, texts[j]);
                if (id < 0)
                    return fail(loop, a, -2, t);
                loop->bus[a->slots[j]] = (double)id;
            }
        }
        got(loop, a);
        break;
    }
    case KIND_SET_STRING: {
        const char **texts = (const char **)a->buffer;
        for (j = 0; j < a->n; ++j)
            texts[j] = robofmu_strings_text(loop->strings, (long)loop->bus[a->slots[j]]);
        sent(loop, a);
        status = ((SetStrings)a->function)(a->component, a->vrs, a->n, texts);
        changed(loop, a);
        break;
    }
    default:
        return fail(loop, a, -1, t);
    }
    if (loop->seconds)
        call_ended(loop, a->instance, started);
    return status > 1 ? fail(loop, a, status, t) : RUN_OK; /* fmi2Discard, fmi2Error, fmi2Fatal */
}

/* Every DO_STEP steps from t; any other action reports failures at t until the
 * first DO_STEP of the list, and at t + h after it. */
/* t_k and the step size of `every` base steps from base step k, by the plan's clock. */
static void window(const Loop *loop, long k, int every, double *t, double *h)
{
    *t = loop->start + (double)k * loop->step_size;
    *h = every > 1 ? (double)every * loop->step_size : loop->step_size;
    if (loop->clock == CLOCK_NANOSECONDS) {
        double t_ns = rint(*t * 1e9), end_ns = t_ns + (double)every * rint(loop->step_size * 1e9);
        *t = t_ns / 1e9;
        *h = end_ns / 1e9 - *t;
    }
}

/* Every DO_STEP steps from t; any other action reports failures at t until the
 * first DO_STEP of the list, and at t + h after it. At base step k >= 0 an action
 * with a rate runs only when k % every == at, and its DO_STEP spans its own step
 * (k < 0: outside the steps, every action runs). */
static int run_actions(Loop *loop, const Actions *list, double t, double h, long k)
{
    int j, result;
    double time = t;
    for (j = 0; j < list->n; ++j) {
        const Action *a = &list->actions[j];
        if (a->every > 1 && k >= 0 && k % a->every != a->at)
            continue;
        if (a->kind == KIND_DO_STEP) {
            double t_step = t, h_step = h;
            if (a->every > 1 && k >= 0)
                window(loop, k - a->at, a->every, &t_step, &h_step);
            if ((result = act(loop, a, t_step, h_step)) != RUN_OK)
                return result;
            time = t + h;
        } else if (a->every > 1 && k >= 0 && a->kind == KIND_SET_REAL_INPUT_DERIVATIVES) {
            double t_own, h_own;         /* a stencil over the instance's own step */
            window(loop, k - a->at, a->every, &t_own, &h_own);
            if ((result = act(loop, a, time, h_own)) != RUN_OK)
                return result;
        } else if ((result = act(loop, a, time, h)) != RUN_OK) {
            return result;
        }
    }
    return RUN_OK;
}

static int diverged(Loop *loop, double time)
{
    int j;
    for (j = 0; j < loop->n_bus; ++j) {
        if (!isfinite(loop->bus[j])) {
            loop->failed_kind = -1;
            loop->failed_slot = j;
            loop->failed_time = time;
            return RUN_DIVERGED;
        }
    }
    return RUN_OK;
}

/* The actions of one phase (initialisation, a recorded point) at time t, outside the steps. */
int robofmu_execute(Loop *loop, const Actions *list, double t)
{
    int result;
    if (loop->seconds)
        loop->mark = now();
    result = run_actions(loop, list, t, loop->step_size, -1);
    if (loop->seconds)
        *loop->master_seconds += now() - loop->mark;
    return result;
}

/* Steps k_begin .. k_end-1; *rows counts the recorded rows (row 0, the initial point, is
 * recorded by the caller). Returns RUN_OK, or a failure with the failed_* fields set. */
int robofmu_run_steps(Loop *loop, long k_begin, long k_end, long *rows)
{
    long k;
    int j, result = RUN_OK;
    if (loop->seconds)
        loop->mark = now();
    for (k = k_begin; k < k_end; ++k) {
        double t, h;
        window(loop, k, 1, &t, &h);
        if ((result = run_actions(loop, &loop->step, t, h, k)) != RUN_OK
                || (result = diverged(loop, t + h)) != RUN_OK)
            break;
        if ((k + 1) % loop->record_every == 0 || loop->stopping) {
            double *row = loop->data + (*rows) * loop->n_record;
            if ((result = run_actions(loop, &loop->record, t + h, h, k)) != RUN_OK
                    || (result = diverged(loop, t + h)) != RUN_OK)
                break;
            for (j = 0; j < loop->n_record; ++j)
                row[j] = loop->bus[loop->record_slots[j]];
            ++*rows;
        }
        if (loop->stopping) {   /* failed_instance asked to stop: the run ends at t + h */
            loop->failed_kind = KIND_DO_STEP;
            loop->failed_time = t + h;
            result = RUN_STOPPED;
            break;
        }
    }
    if (loop->seconds)
        *loop->master_seconds += now() - loop->mark;
    return result;
}

/* The layout of the structs, for the test against the ctypes mirror in c_loop.py:
 * sizeof(Action), the offset of each of its fields, sizeof(Actions), sizeof(Loop),
 * the offset of each of its fields. Returns how many numbers it wrote. */
int robofmu_layout(long *out, int capacity)
{
    long values[] = {
        (long)sizeof(Action), (long)offsetof(Action, kind), (long)offsetof(Action, instance),
        (long)offsetof(Action, function), (long)offsetof(Action, component), (long)offsetof(Action, vrs),
        (long)offsetof(Action, n), (long)offsetof(Action, values), (long)offsetof(Action, slots),
        (long)offsetof(Action, targets), (long)offsetof(Action, skip), (long)offsetof(Action, inputs),
        (long)offsetof(Action, orders), (long)offsetof(Action, weights), (long)offsetof(Action, width),
        (long)offsetof(Action, power), (long)offsetof(Action, buffer), (long)offsetof(Action, status_function),
        (long)offsetof(Action, every), (long)offsetof(Action, at), (long)offsetof(Action, ends),
        (long)offsetof(Action, n_ends),
        (long)sizeof(Actions), (long)offsetof(Actions, actions), (long)offsetof(Actions, n),
        (long)sizeof(Loop), (long)offsetof(Loop, step), (long)offsetof(Loop, record),
        (long)offsetof(Loop, bus), (long)offsetof(Loop, n_bus), (long)offsetof(Loop, record_slots),
        (long)offsetof(Loop, n_record), (long)offsetof(Loop, data), (long)offsetof(Loop, record_every),
        (long)offsetof(Loop, start), (long)offsetof(Loop, step_size), (long)offsetof(Loop, clock),
        (long)offsetof(Loop, n_instances), (long)offsetof(Loop, seconds),
        (long)offsetof(Loop, master_seconds), (long)offsetof(Loop, mark), (long)offsetof(Loop, generation), (long)offsetof(Loop, got),
        (long)offsetof(Loop, sent), (long)offsetof(Loop, track), (long)offsetof(Loop, strings),
        (long)offsetof(Loop, stopped), (long)offsetof(Loop, stopping),
        (long)offsetof(Loop, failed_instance), (long)offsetof(Loop, failed_kind),
        (long)offsetof(Loop, failed_status), (long)offsetof(Loop, failed_slot),
        (long)offsetof(Loop, failed_time),
    };
    int n = (int)(sizeof(values) / sizeof(values[0])), k;
    for (k = 0; k < n && k < capacity; ++k)
        out[k] = values[k];
    return n;
}
