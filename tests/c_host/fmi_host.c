/*
 * fmi_host.c - a minimal FMI 2.0 Co-Simulation host in C, as a C tool uses an FMU: no Python
 * of its own, no LD_PRELOAD, the FMU's binary opened with dlopen.  Compiled and run by
 * tests/test_c_host.py.
 *
 *   fmi_host STEPS H  DIR ID GUID VR  [DIR ID GUID VR ...]
 *
 * For each FMU (an extracted FMU folder DIR, its model identifier ID, the GUID to pass, the
 * value reference VR of a Real output): dlopen DIR/binaries/linux64/ID.so once; then three
 * rounds of instantiate all, initialize, STEPS steps of H, print "round FMU t value" of VR,
 * terminate, free.  Then every FMU but the first is dlclosed and opened again for a fourth
 * round (a host that unloads and reloads an FMU), and the program returns from main with the
 * first FMU still loaded: both ways a library can leave a process are exercised.
 * Exit status: 0 all well, 2 usage, 3 an fmi2Instantiate returned NULL, 4 another FMI call
 * failed, 5 dlopen/dlsym failed.
 */
#define _GNU_SOURCE
#include <dlfcn.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

typedef void *fmi2Component;
typedef unsigned int fmi2ValueReference;
typedef int fmi2Status; /* 0 OK, 1 Warning, 2 Discard, 3 Error, 4 Fatal */

typedef struct {
    void (*logger)(void *, const char *, fmi2Status, const char *, const char *, ...);
    void *(*allocateMemory)(size_t, size_t);
    void (*freeMemory)(void *);
    void (*stepFinished)(void *, fmi2Status);
    void *componentEnvironment;
} Callbacks;

typedef struct {
    const char *dir, *id, *guid;
    fmi2ValueReference vr;
    void *library;
    fmi2Component (*instantiate)(const char *, int, const char *, const char *, const Callbacks *,
                                 int, int);
    void (*free_instance)(fmi2Component);
    fmi2Status (*setup)(fmi2Component, int, double, double, int, double);
    fmi2Status (*enter_init)(fmi2Component);
    fmi2Status (*exit_init)(fmi2Component);
    fmi2Status (*do_step)(fmi2Component, double, double, int);
    fmi2Status (*get_real)(fmi2Component, const fmi2ValueReference *, size_t, double *);
    fmi2Status (*terminate)(fmi2Component);
} Fmu;

static void logger(void *env, const char *instance, fmi2Status status, const char *category,
                   const char *message, ...)
{
    va_list args;
    (void)env;
    printf("log %s status=%d [%s] ", instance, status, category ? category : "");
    va_start(args, message);
    vprintf(message, args);
    va_end(args);
    printf("\n");
}

static const Callbacks CALLBACKS = {logger, calloc, free, NULL, NULL};

static int symbol(Fmu *fmu, const char *name, void *slot, size_t size)
{
    void *found = dlsym(fmu->library, name);
    if (found == NULL) {
        fprintf(stderr, "%s: no %s\n", fmu->id, name);
        return 0;
    }
    memcpy(slot, &found, size);
    return 1;
}

#define SYMBOL(field, name) symbol(fmu, name, &fmu->field, sizeof fmu->field)

static int open_fmu(Fmu *fmu)
{
    char path[4096];
    snprintf(path, sizeof path, "%s/binaries/linux64/%s.so", fmu->dir, fmu->id);
    fmu->library = dlopen(path, RTLD_NOW | RTLD_LOCAL);
    if (fmu->library == NULL) {
        fprintf(stderr, "dlopen %s: %s\n", path, dlerror());
        return 0;
    }
    return SYMBOL(instantiate, "fmi2Instantiate") && SYMBOL(free_instance, "fmi2FreeInstance")
           && SYMBOL(setup, "fmi2SetupExperiment")
           && SYMBOL(enter_init, "fmi2EnterInitializationMode")
           && SYMBOL(exit_init, "fmi2ExitInitializationMode") && SYMBOL(do_step, "fmi2DoStep")
           && SYMBOL(get_real, "fmi2GetReal") && SYMBOL(terminate, "fmi2Terminate");
}

/* One round over every FMU: 0 or the exit status. */
static int run_round(int round, Fmu *fmus, int n, int steps, double h)
{
    fmi2Component instances[16];
    char uri[4200], name[64];
    int i, k;

    for (i = 0; i < n; ++i) {
        snprintf(uri, sizeof uri, "file://%s/resources", fmus[i].dir);
        snprintf(name, sizeof name, "%s_%d", fmus[i].id, round);
        instances[i] = fmus[i].instantiate(name, 1 /* fmi2CoSimulation */, fmus[i].guid, uri,
                                           &CALLBACKS, 0, 0);
        if (instances[i] == NULL) {
            printf("instantiate %s returned NULL\n", name);
            return 3;
        }
        if (fmus[i].setup(instances[i], 0, 0.0, 0.0, 0, 0.0) > 1
            || fmus[i].enter_init(instances[i]) > 1 || fmus[i].exit_init(instances[i]) > 1)
            return 4;
    }
    for (k = 0; k < steps; ++k)
        for (i = 0; i < n; ++i)
            if (fmus[i].do_step(instances[i], k * h, h, 1) > 1)
                return 4;
    for (i = 0; i < n; ++i) {
        double value;
        if (fmus[i].get_real(instances[i], &fmus[i].vr, 1, &value) > 1
            || fmus[i].terminate(instances[i]) > 1)
            return 4;
        printf("round %d %s %.17g %.17g\n", round, fmus[i].id, steps * h, value);
        fmus[i].free_instance(instances[i]);
    }
    return 0;
}

int main(int argc, char **argv)
{
    Fmu fmus[16];
    int n, i, round, status, steps;
    double h;

    if (argc < 7 || (argc - 3) % 4 != 0 || (argc - 3) / 4 > 16) {
        fprintf(stderr, "usage: %s STEPS H DIR ID GUID VR [DIR ID GUID VR ...]\n", argv[0]);
        return 2;
    }
    steps = atoi(argv[1]);
    h = atof(argv[2]);
    n = (argc - 3) / 4;
    memset(fmus, 0, sizeof fmus);
    for (i = 0; i < n; ++i) {
        fmus[i].dir = argv[3 + 4 * i];
        fmus[i].id = argv[4 + 4 * i];
        fmus[i].guid = argv[5 + 4 * i];
        fmus[i].vr = (fmi2ValueReference)strtoul(argv[6 + 4 * i], NULL, 10);
        if (!open_fmu(&fmus[i]))
            return 5;
    }
    for (round = 1; round <= 3; ++round)
        if ((status = run_round(round, fmus, n, steps, h)) != 0)
            return status;
    for (i = 1; i < n; ++i) {
        dlclose(fmus[i].library);
        if (!open_fmu(&fmus[i]))
            return 5;
    }
    if ((status = run_round(4, fmus, n, steps, h)) != 0)
        return status;
    for (i = 1; i < n; ++i)
        dlclose(fmus[i].library);
    printf("done\n");
    return 0; /* the first FMU is still loaded: its library leaves with the process */
}
