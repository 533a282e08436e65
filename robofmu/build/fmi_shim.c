/*
 * fmi_shim.c - FMI 2.0 Co-Simulation shim in front of pythonfmu's export library.
 *
 * Why this exists
 * ---------------
 * pythonfmu 0.7.0's prebuilt library turns every Python exception raised in a
 * slave method into fmi2Fatal, which by the FMI 2.0 standard means "all FMU
 * instances are corrupted".  Our models raise Python exceptions for bad
 * parameters and non-finite states; the interpreter and the other instances
 * are intact (as long as the failed instance is left alone, see "retired"
 * below), so the honest status is fmi2Error.  pythonfmu's C++ cannot be
 * rebuilt here, so this library is installed as binaries/linux64/<id>.so and
 * loads pythonfmu's original, renamed to <id>_pythonfmu.so, from the same
 * directory (see robofmu/build/shim.py).  Every FMI call is forwarded; only the
 * "Python exception" flavour of fmi2Fatal is rewritten to fmi2Error.
 *
 * How a Python exception is recognised
 * ------------------------------------
 * pythonfmu catches its internal fatal_error, logs e.what() - which starts
 * with "Fatal py exception encountered: [<method>] ..." - and returns
 * fmi2Fatal.  The shim's logger sees that message and sets a per-instance
 * flag; a wrapped call that returns fmi2Fatal with the flag set during that
 * very call is reported as fmi2Error.  Any other fmi2Fatal passes through.
 *
 * pythonfmu only calls the logger while debug logging is on (and, after
 * fmi2SetDebugLogging with categories, only for the listed categories; the
 * exception message has no category at all).  Measured with 0.7.0: with
 * loggingOn = fmi2False the exception message never reaches any logger, so
 * the flag alone would be blind exactly when hosts run "quietly" (fmpy's
 * simulate_fmu does).  The shim therefore always instantiates the inner
 * library with loggingOn = fmi2True, never passes the host's category filter
 * down, and applies the host's filter itself, exactly as pythonfmu's PyLogger
 * would have - except that fmi2Error/fmi2Fatal messages are always forwarded
 * (as the FMU SDK's fmuTemplate does): an error status without its
 * explanation is useless.  So the host sees the Python message even with
 * logging off, and the flag is reliable.  We deliberately do not treat every
 * inner fmi2Fatal as fmi2Error: that would silently rely on pythonfmu having
 * no other fatal path in some future release.
 *
 * The exception message is forwarded with status fmi2Error and category
 * "logStatusError" (declared in every pythonfmu modelDescription), so the log
 * agrees with the returned status.
 *
 * After a Python exception the instance is retired
 * ------------------------------------------------
 * pythonfmu 0.7.0's handle_py_exception() calls cleanPyObject(), which
 * Py_XDECREFs the slave object, its log queue and the slave class but leaves
 * the pointers set.  Every later use of that instance - fmi2Get*, fmi2Reset
 * (re-initialize() decrefs again) and even fmi2FreeInstance (the destructor
 * runs cleanPyObject() a second time) - is a use-after-free / double decref
 * inside the host's Python interpreter.  Measured: the slave object's
 * refcount drops by one at the exception and by one more at FreeInstance, and
 * a few such cycles segfault the process in the garbage collector (un-shimmed,
 * or shimmed without this rule).  So the state after a Python exception is only "error,
 * nothing else harmed" if pythonfmu never touches that instance again.  The
 * shim therefore retires the instance: every further call except
 * fmi2FreeInstance returns fmi2Error without reaching pythonfmu (fmi2Reset
 * cannot be offered), and fmi2FreeInstance frees only the wrapper, leaking
 * pythonfmu's small C++ component on purpose.  The first cleanPyObject() was a
 * legitimate release of the instance's references, so nothing else leaks or
 * dangles.
 *
 * Message text
 * ------------
 * pythonfmu passes the message text as the logger's *format* argument with no
 * variadic arguments (its debugLog calls logger(env, name, status, category,
 * message.c_str())).  A Python message containing '%' (say "duty 50%s") is
 * therefore undefined behaviour for any printf-style consumer; we observed
 * garbage bytes with the un-shimmed FMU.  Since pythonfmu is the only caller
 * of the shim's logger, the shim treats the "format" as literal text rather
 * than vsnprintf'ing it.  It hands the text to the host as the format with
 * every '%' doubled and no arguments: a printf-style host prints the text
 * as is, and a host that does not format (fmpy's plain ctypes logger, which
 * cannot read C varargs; robofmu's master) still receives the message itself
 * instead of a bare "%s".  If a future pythonfmu passes real format
 * arguments this must be revisited.
 *
 * A C host (issue 12)
 * --------------------
 * pythonfmu's library embeds CPython but does not link libpython: its Py*
 * symbols are undefined and resolved from the process's global scope when it
 * is loaded, so a host without Python got "undefined symbol: _Py_NoneStruct"
 * unless it was started with LD_PRELOAD=libpython.  Before loading pythonfmu's
 * library the shim therefore looks for Py_IsInitialized in the global scope
 * (a Python host - fmpy, libcosimpy, robofmu - has it) and, if it is absent,
 * loads libpython itself with RTLD_GLOBAL (and RTLD_NODELETE: extension
 * modules such as numpy's keep using it), from the path recorded at build
 * time in <id>_shim.txt or from $ROBOFMU_LIBPYTHON.  If the interpreter is
 * not running yet, the shim starts it (Py_InitializeEx(0): no signal handlers
 * taken from the host), with the program name of the Python recorded at
 * build time ($ROBOFMU_PYTHON overrides; it decides sys.prefix, so a virtual
 * environment's numpy is found), and releases the GIL for pythonfmu's
 * PyGILState_Ensure.  The shim never finalizes that interpreter: CPython is
 * not made to be initialized twice in a process (numpy refuses to be imported
 * again), and a host may unload and load an FMU again; the operating system
 * reclaims it at exit.  A Python host's interpreter is never touched.
 * (Two FMUs' shims instantiated for the very first time at the same moment
 * from two threads of a C host could both try to start the interpreter: each
 * shim copy has its own once-flag.  The hosts tried instantiate one at a time.)
 *
 * Exit
 * ----
 * pythonfmu 0.7.0 (PySlaveInstance.cpp) keeps a global
 * std::shared_ptr<PyState>, created by the first fmi2Instantiate, and resets it
 * in finalizePythonInterpreter(), which it also runs as an
 * __attribute__((destructor)).  Its library has STB_GNU_UNIQUE symbols (from
 * libstdc++'s templates), which makes glibc keep it loaded whatever dlclose
 * says (measured: after fmpy freed an FMU the shim is unmapped, pythonfmu's
 * library is not).  So at process exit the shared_ptr's C++ destructor runs
 * first (an exit handler registered when the library was loaded), and then
 * _dl_fini runs the destructor, which resets the destroyed shared_ptr: a read
 * and a decrement inside the freed control block (valgrind: "Invalid read of
 * size 4 at finalizePythonInterpreter ... by _dl_fini").  Depending on what
 * the heap allocator had put there, glibc aborts ("free(): corrupted unsorted
 * chunks" in the FMU Compliance Checker, "corrupted double-linked list" in a
 * Python host such as `python -m fmpy.cli simulate`) or nothing shows.
 * The shim calls pythonfmu's finalizePythonInterpreter itself while that is
 * still safe: when the host unloads the shim, and from an exit handler that
 * it registers after pythonfmu's library is loaded (exit handlers run in
 * reverse order of registration, so it runs before the C++ destructor).  The
 * shared_ptr is then empty and both later resets do nothing.  Since the
 * shim (or the Python host) started the interpreter before pythonfmu's
 * PyState was made, that PyState found Python initialized and owns nothing:
 * dropping it only joins its finished thread, in either kind of host.
 *
 * GUID
 * ----
 * FMI 2.0 expects fmi2Instantiate to check that the GUID the host passes is
 * the one of the modelDescription.xml the binary belongs to; pythonfmu
 * accepts any.  <id>_shim.txt records the FMU's GUID (robofmu makes it a hash
 * of the FMU's contents); another GUID is logged with the reason and
 * fmi2Instantiate returns NULL.
 *
 * Lifetime notes
 * --------------
 * pythonfmu keeps the fmi2CallbackFunctions *pointer* it is given and
 * dereferences it on every log call, so the forwarded copy lives in the
 * wrapper, never on the stack.  The inner library is loaded once per shim
 * copy; when the host unloads the shim, the shim releases pythonfmu's
 * interpreter state (see "Exit") and dlcloses it, which glibc ignores for
 * this library.  A retired instance's leaked component stays allocated but
 * is never called again.
 *
 * Input and output derivatives
 * ----------------------------
 * pythonfmu 0.7 answers fmi2SetRealInputDerivatives and fmi2GetRealOutputDerivatives with
 * "FMI function not supported".  robofmu's authoring layer (RobotFmu in
 * robofmu/authoring/robot_fmu.py) answers fmi2SetReal / fmi2GetReal of hidden value
 * references instead: the derivative of order d of the variable vr is
 * (d << DERIVATIVE_SHIFT) | vr, outside the model description.  The shim checks the orders
 * (1 .. MAX_DERIVATIVE_ORDER, else fmi2Error naming the order, without reaching Python) and
 * the value references, translates, and forwards; see "Derivatives" below.  A host cannot
 * reach the hidden references through fmi2SetReal / fmi2GetReal: an error naming the
 * reference.  What the FMU does with the derivatives (FMI 2.0 section 4.2.1: they apply to
 * the next fmi2DoStep only, a new fmi2SetReal of the input resets them) is RobotFmu's.
 * fmi2SetRealInputDerivatives, called before every step under a hold, is the exception to
 * forwarding: the model gives the shim the address of an array of doubles once (fmi2GetReal
 * of the hidden reference DERIVATIVE_BUFFER), and the shim writes usable derivatives into it
 * itself, without a Python call (measured: a forwarded call cost about as much as the Python
 * work of using the derivatives); what the model must name goes to it as before.
 *
 * Build: cc -shared -fPIC -O2 -std=c99 -ffp-contract=off -Wall -Wextra -o fmi_shim.so fmi_shim.c -ldl -lm
 * No FMI headers are needed; the types below follow FMI 2.0 fmi2TypesPlatform.h
 * and fmi2FunctionTypes.h.
 */

#define _GNU_SOURCE /* dladdr/Dl_info and strdup under -std=c99 */

#include <dlfcn.h>
#include <math.h>
#include <pthread.h>
#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

/* ---- FMI 2.0 types (fmi2TypesPlatform.h, fmi2FunctionTypes.h) ---------- */

typedef void *fmi2Component;
typedef void *fmi2ComponentEnvironment;
typedef void *fmi2FMUstate;
typedef unsigned int fmi2ValueReference;
typedef double fmi2Real;
typedef int fmi2Integer;
typedef int fmi2Boolean;
typedef char fmi2Char;
typedef const fmi2Char *fmi2String;
typedef char fmi2Byte;

#define fmi2True 1
#define fmi2False 0

typedef enum {
    fmi2OK,
    fmi2Warning,
    fmi2Discard,
    fmi2Error,
    fmi2Fatal,
    fmi2Pending
} fmi2Status;

typedef enum { fmi2ModelExchange, fmi2CoSimulation } fmi2Type;

typedef enum {
    fmi2DoStepStatus,
    fmi2PendingStatus,
    fmi2LastSuccessfulTime,
    fmi2Terminated
} fmi2StatusKind;

typedef void (*fmi2CallbackLogger)(fmi2ComponentEnvironment componentEnvironment,
                                   fmi2String instanceName, fmi2Status status,
                                   fmi2String category, fmi2String message, ...);
typedef void *(*fmi2CallbackAllocateMemory)(size_t nobj, size_t size);
typedef void (*fmi2CallbackFreeMemory)(void *obj);
typedef void (*fmi2StepFinished)(fmi2ComponentEnvironment componentEnvironment,
                                 fmi2Status status);

typedef struct {
    const fmi2CallbackLogger logger;
    const fmi2CallbackAllocateMemory allocateMemory;
    const fmi2CallbackFreeMemory freeMemory;
    const fmi2StepFinished stepFinished;
    const fmi2ComponentEnvironment componentEnvironment;
} fmi2CallbackFunctions;

/* ---- The inner (pythonfmu) library --------------------------------------- */

typedef struct {
    fmi2Component (*Instantiate)(fmi2String, fmi2Type, fmi2String, fmi2String,
                                 const fmi2CallbackFunctions *, fmi2Boolean,
                                 fmi2Boolean);
    void (*FreeInstance)(fmi2Component);
    fmi2Status (*SetDebugLogging)(fmi2Component, fmi2Boolean, size_t,
                                  const fmi2String[]);
    fmi2Status (*SetupExperiment)(fmi2Component, fmi2Boolean, fmi2Real,
                                  fmi2Real, fmi2Boolean, fmi2Real);
    fmi2Status (*EnterInitializationMode)(fmi2Component);
    fmi2Status (*ExitInitializationMode)(fmi2Component);
    fmi2Status (*Terminate)(fmi2Component);
    fmi2Status (*Reset)(fmi2Component);
    fmi2Status (*GetReal)(fmi2Component, const fmi2ValueReference[], size_t,
                          fmi2Real[]);
    fmi2Status (*GetInteger)(fmi2Component, const fmi2ValueReference[], size_t,
                             fmi2Integer[]);
    fmi2Status (*GetBoolean)(fmi2Component, const fmi2ValueReference[], size_t,
                             fmi2Boolean[]);
    fmi2Status (*GetString)(fmi2Component, const fmi2ValueReference[], size_t,
                            fmi2String[]);
    fmi2Status (*SetReal)(fmi2Component, const fmi2ValueReference[], size_t,
                          const fmi2Real[]);
    fmi2Status (*SetInteger)(fmi2Component, const fmi2ValueReference[], size_t,
                             const fmi2Integer[]);
    fmi2Status (*SetBoolean)(fmi2Component, const fmi2ValueReference[], size_t,
                             const fmi2Boolean[]);
    fmi2Status (*SetString)(fmi2Component, const fmi2ValueReference[], size_t,
                            const fmi2String[]);
    fmi2Status (*GetFMUstate)(fmi2Component, fmi2FMUstate *);
    fmi2Status (*SetFMUstate)(fmi2Component, fmi2FMUstate);
    fmi2Status (*FreeFMUstate)(fmi2Component, fmi2FMUstate *);
    fmi2Status (*SerializedFMUstateSize)(fmi2Component, fmi2FMUstate, size_t *);
    fmi2Status (*SerializeFMUstate)(fmi2Component, fmi2FMUstate, fmi2Byte[],
                                    size_t);
    fmi2Status (*DeSerializeFMUstate)(fmi2Component, const fmi2Byte[], size_t,
                                      fmi2FMUstate *);
    fmi2Status (*GetDirectionalDerivative)(fmi2Component,
                                           const fmi2ValueReference[], size_t,
                                           const fmi2ValueReference[], size_t,
                                           const fmi2Real[], fmi2Real[]);
    fmi2Status (*SetRealInputDerivatives)(fmi2Component,
                                          const fmi2ValueReference[], size_t,
                                          const fmi2Integer[], const fmi2Real[]);
    fmi2Status (*GetRealOutputDerivatives)(fmi2Component,
                                           const fmi2ValueReference[], size_t,
                                           const fmi2Integer[], fmi2Real[]);
    fmi2Status (*DoStep)(fmi2Component, fmi2Real, fmi2Real, fmi2Boolean);
    fmi2Status (*CancelStep)(fmi2Component);
    fmi2Status (*GetStatus)(fmi2Component, const fmi2StatusKind, fmi2Status *);
    fmi2Status (*GetRealStatus)(fmi2Component, const fmi2StatusKind, fmi2Real *);
    fmi2Status (*GetIntegerStatus)(fmi2Component, const fmi2StatusKind,
                                   fmi2Integer *);
    fmi2Status (*GetBooleanStatus)(fmi2Component, const fmi2StatusKind,
                                   fmi2Boolean *);
    fmi2Status (*GetStringStatus)(fmi2Component, const fmi2StatusKind,
                                  fmi2String *);
} InnerApi;

#define INNER_SUFFIX "_pythonfmu.so"
#define PY_EXCEPTION_PREFIX "Fatal py exception encountered"
#define SHIM_PATH_MAX 4096

static pthread_once_t g_load_once = PTHREAD_ONCE_INIT;
static void *g_inner_handle; /* non-NULL once every symbol resolved */
static InnerApi g_inner;
static char g_load_error[SHIM_PATH_MAX + 256]; /* room for a path plus text */

/* ISO C has no conversion from void* to a function pointer; memcpy is the
 * warning-free way to store dlsym's result into a typed slot. */
static int resolve(void *handle, const char *name, void *slot, size_t size)
{
    void *sym = dlsym(handle, name);
    if (sym == NULL)
        return 0;
    memcpy(slot, &sym, size);
    return 1;
}

#define RESOLVE(field)                                                         \
    if (!resolve(handle, "fmi2" #field, &api.field, sizeof api.field)) {       \
        missing = "fmi2" #field;                                               \
        goto fail_symbol;                                                      \
    }

/* "<directory of this library>/<its stem><suffix>": the inner library and the
 * settings file sit next to the shim.  0 (and g_load_error) on failure. */
static int sibling_path(const char *suffix, char *path, size_t size)
{
    Dl_info info;
    const char *self, *slash, *base;
    size_t dir_len, stem_len, base_len;

    /* Any object defined in this file identifies the shim's own file. */
    if (!dladdr(&g_load_once, &info) || info.dli_fname == NULL) {
        snprintf(g_load_error, sizeof g_load_error,
                 "FMI shim: cannot determine its own file name (dladdr)");
        return 0;
    }
    self = info.dli_fname;
    slash = strrchr(self, '/');
    base = slash ? slash + 1 : self;
    /* "./" keeps dlopen from searching LD_LIBRARY_PATH for a bare name. */
    dir_len = slash ? (size_t)(slash - self) : 1;
    base_len = strlen(base);
    stem_len = base_len;
    if (base_len > 3 && strcmp(base + base_len - 3, ".so") == 0)
        stem_len -= 3;
    if (dir_len + 1 + stem_len + strlen(suffix) + 1 > size) {
        snprintf(g_load_error, sizeof g_load_error,
                 "FMI shim: path too long: %s", self);
        return 0;
    }
    snprintf(path, size, "%.*s/%.*s%s", (int)dir_len, slash ? self : ".",
             (int)stem_len, base, suffix);
    return 1;
}

/* ---- Settings, the host's Python, the exit (see "A C host" and "Exit") --- */

#define SETTINGS_SUFFIX "_shim.txt"
#define LIBPYTHON_VARIABLE "ROBOFMU_LIBPYTHON"
#define PYTHON_VARIABLE "ROBOFMU_PYTHON"

static char g_guid[256];                 /* the GUID this binary was built for */
static char g_libpython[SHIM_PATH_MAX];  /* recorded at build time; may be empty */
static char g_python[SHIM_PATH_MAX];     /* the Python executable of the build */
static int g_model_array;                /* the model hands over its input array (DERIVATIVE_BUFFER) */
static void (*g_finalize_inner)(void);   /* pythonfmu's finalizePythonInterpreter */
static int g_inner_finalized;

static void log_to_host(const fmi2CallbackFunctions *host, fmi2String instanceName,
                        fmi2Status status, fmi2String category, const char *text);

/* <id>_shim.txt: "key=value" lines written by robofmu/build/shim.py. */
static int read_settings(void)
{
    char path[SHIM_PATH_MAX], line[SHIM_PATH_MAX + 64];
    FILE *file;

    if (!sibling_path(SETTINGS_SUFFIX, path, sizeof path))
        return 0;
    file = fopen(path, "r");
    if (file == NULL) {
        snprintf(g_load_error, sizeof g_load_error,
                 "FMI shim: cannot read its settings %s", path);
        return 0;
    }
    while (fgets(line, sizeof line, file) != NULL) {
        char *value = strchr(line, '=');
        if (value == NULL || line[0] == '#')
            continue;
        *value++ = '\0';
        value[strcspn(value, "\r\n")] = '\0';
        if (strcmp(line, "guid") == 0)
            snprintf(g_guid, sizeof g_guid, "%s", value);
        else if (strcmp(line, "libpython") == 0)
            snprintf(g_libpython, sizeof g_libpython, "%s", value);
        else if (strcmp(line, "python") == 0)
            snprintf(g_python, sizeof g_python, "%s", value);
        else if (strcmp(line, "model_array") == 0)
            g_model_array = strcmp(value, "1") == 0;
    }
    fclose(file);
    if (g_guid[0] == '\0') {
        snprintf(g_load_error, sizeof g_load_error,
                 "FMI shim: %s names no guid", path);
        return 0;
    }
    return 1;
}

static const char *setting(const char *variable, const char *recorded)
{
    const char *value = getenv(variable);
    return value != NULL && value[0] != '\0' ? value : recorded;
}

/* The functions of libpython the shim needs, resolved from `scope`. */
typedef struct {
    int (*IsInitialized)(void);
    void (*InitializeEx)(int);
    void *(*SaveThread)(void);
    void *(*DecodeLocale)(const char *, size_t *); /* wchar_t *; optional */
    void (*SetProgramName)(const void *);           /* optional (gone in 3.13) */
} PythonApi;

static int resolve_python(void *scope, PythonApi *py)
{
    memset(py, 0, sizeof *py);
    resolve(scope, "Py_DecodeLocale", &py->DecodeLocale, sizeof py->DecodeLocale);
    resolve(scope, "Py_SetProgramName", &py->SetProgramName, sizeof py->SetProgramName);
    return resolve(scope, "Py_IsInitialized", &py->IsInitialized, sizeof py->IsInitialized)
           && resolve(scope, "Py_InitializeEx", &py->InitializeEx, sizeof py->InitializeEx)
           && resolve(scope, "PyEval_SaveThread", &py->SaveThread, sizeof py->SaveThread);
}

/* Make sure the process has a running CPython before pythonfmu's library is
 * loaded (its Py* symbols are undefined, resolved from the global scope).
 * A Python host has one: nothing is done.  A C host gets libpython loaded
 * RTLD_GLOBAL (and never unloaded), and an interpreter initialized without
 * signal handlers, with the GIL released for pythonfmu's PyGILState_Ensure.
 * The shim never finalizes it, so pythonfmu's own PyState never owns it. */
static int ensure_python(void)
{
    PythonApi py;
    const char *program;

    if (!resolve_python(RTLD_DEFAULT, &py)) {
        const char *library = setting(LIBPYTHON_VARIABLE, g_libpython);
        void *handle;
        if (library[0] == '\0') {
            snprintf(g_load_error, sizeof g_load_error,
                     "FMI shim: this host has no Python and the FMU records no "
                     "shared libpython; set %s to one (with numpy installed)",
                     LIBPYTHON_VARIABLE);
            return 0;
        }
        handle = dlopen(library, RTLD_NOW | RTLD_GLOBAL | RTLD_NODELETE);
        if (handle == NULL || !resolve_python(handle, &py)) {
            const char *err = handle == NULL ? dlerror() : "not a libpython";
            snprintf(g_load_error, sizeof g_load_error,
                     "FMI shim: this host has no Python and %s cannot be loaded "
                     "(%s); set %s to a shared libpython 3 with numpy",
                     library, err ? err : "unknown error", LIBPYTHON_VARIABLE);
            return 0;
        }
    }
    if (py.IsInitialized())
        return 1;
    program = setting(PYTHON_VARIABLE, g_python);
    /* (A program that does not exist here, say on another machine, is harmless:
     * CPython then falls back to libpython's own prefix; measured.) */
    if (program[0] != '\0' && py.DecodeLocale != NULL && py.SetProgramName != NULL) {
        /* Python keeps the pointer: deliberately never freed.  The program
         * name decides sys.prefix, so a virtual environment's packages are found. */
        void *wide = py.DecodeLocale(program, NULL);
        if (wide != NULL)
            py.SetProgramName(wide);
    }
    py.InitializeEx(0);
    py.SaveThread();
    return 1;
}

/* pythonfmu's finalizePythonInterpreter drops its global PyState; see "Exit".
 * Once per loaded shim; harmless in a Python host (the PyState owns nothing). */
static void finalize_inner(void)
{
    if (g_finalize_inner != NULL && !g_inner_finalized) {
        g_inner_finalized = 1;
        g_finalize_inner();
    }
}

/* Registered after pythonfmu's library is loaded, so it runs before that
 * library's own exit-time destructor of the PyState (exit handlers run in
 * reverse order of registration); also run by dlclose of the shim. */
static void finalize_at_exit(void) { finalize_inner(); }

static void arm_exit_finalizer(void *handle)
{
    if (resolve(handle, "finalizePythonInterpreter", &g_finalize_inner,
                sizeof g_finalize_inner))
        atexit(finalize_at_exit);
}

/* FMI 2.0 (2.1.5 fmi2Instantiate): the GUID must match the one of the
 * modelDescription.xml this binary was built with. */
static int guid_matches(const fmi2CallbackFunctions *functions, const char *name,
                        fmi2String fmuGUID)
{
    char text[sizeof g_guid * 2 + 256];
    if (fmuGUID != NULL && strcmp(fmuGUID, g_guid) == 0)
        return 1;
    snprintf(text, sizeof text,
             "fmi2Instantiate: GUID \"%s\" does not match this FMU's binary, built "
             "for \"%s\": the host read the modelDescription.xml of another FMU or "
             "of another build of it", fmuGUID ? fmuGUID : "(null)", g_guid);
    log_to_host(functions, name, fmi2Error, "logStatusError", text);
    return 0;
}

/* Runs once (pthread_once): hosts may instantiate from several threads. */
static void load_inner(void)
{
    char path[SHIM_PATH_MAX];
    void *handle;
    InnerApi api;
    const char *missing;

    if (!read_settings() || !ensure_python())
        return; /* g_load_error says why */
    if (!sibling_path(INNER_SUFFIX, path, sizeof path))
        return;

    handle = dlopen(path, RTLD_NOW | RTLD_LOCAL);
    if (handle == NULL) {
        const char *err = dlerror();
        snprintf(g_load_error, sizeof g_load_error,
                 "FMI shim: cannot load pythonfmu library: %s",
                 err ? err : path);
        return;
    }

    memset(&api, 0, sizeof api);
    RESOLVE(Instantiate)
    RESOLVE(FreeInstance)
    RESOLVE(SetDebugLogging)
    RESOLVE(SetupExperiment)
    RESOLVE(EnterInitializationMode)
    RESOLVE(ExitInitializationMode)
    RESOLVE(Terminate)
    RESOLVE(Reset)
    RESOLVE(GetReal)
    RESOLVE(GetInteger)
    RESOLVE(GetBoolean)
    RESOLVE(GetString)
    RESOLVE(SetReal)
    RESOLVE(SetInteger)
    RESOLVE(SetBoolean)
    RESOLVE(SetString)
    RESOLVE(GetFMUstate)
    RESOLVE(SetFMUstate)
    RESOLVE(FreeFMUstate)
    RESOLVE(SerializedFMUstateSize)
    RESOLVE(SerializeFMUstate)
    RESOLVE(DeSerializeFMUstate)
    RESOLVE(GetDirectionalDerivative)
    RESOLVE(SetRealInputDerivatives)
    RESOLVE(GetRealOutputDerivatives)
    RESOLVE(DoStep)
    RESOLVE(CancelStep)
    RESOLVE(GetStatus)
    RESOLVE(GetRealStatus)
    RESOLVE(GetIntegerStatus)
    RESOLVE(GetBooleanStatus)
    RESOLVE(GetStringStatus)

    g_inner = api;
    g_inner_handle = handle;
    arm_exit_finalizer(handle);
    return;

fail_symbol:
    snprintf(g_load_error, sizeof g_load_error,
             "FMI shim: %s does not export %s", path, missing);
    dlclose(handle);
}

#undef RESOLVE

/* Runs when the host dlcloses the shim (fmpy does after fmi2FreeInstance).
 * pythonfmu's library stays mapped whatever dlclose is told (see "Exit"),
 * so its interpreter state is released first, while it is still safe. */
__attribute__((destructor)) static void unload_inner(void)
{
    if (g_inner_handle != NULL) {
        finalize_inner();
        dlclose(g_inner_handle);
        g_inner_handle = NULL;
    }
}

/* ---- Instances ----------------------------------------------------------- */

typedef struct {
    fmi2Component inner;            /* NULL until the inner fmi2Instantiate returns */
    fmi2CallbackFunctions host;     /* the host's callbacks, verbatim */
    fmi2CallbackFunctions forwarded; /* what pythonfmu sees; must outlive the instance */
    char *instanceName;
    int pyExceptionLogged;          /* set by shim_logger, cleared by every call */
    int retired;                    /* a Python exception happened: never call inner again */
    /* The host's debug-logging filter, applied here instead of in pythonfmu. */
    fmi2Boolean loggingOn;
    size_t nCategories;
    char **categories;
    /* Input derivatives (see "Derivatives"): the model's array, asked for at the first
     * fmi2SetRealInputDerivatives (NULL until then, or if it was not given), and the element
     * of each input's value reference (-1: not an input) for value references < elementSpan. */
    int derivativeBufferAsked;
    double *derivativeBuffer;
    int deferInputs; /* step mode: an fmi2SetReal of inputs only is kept here (see keep_input_values) */
    size_t nInputElements;
    long *elementOf;
    size_t elementSpan;
} ShimInstance;

static void free_categories(char **categories, size_t n)
{
    size_t i;
    if (categories == NULL)
        return;
    for (i = 0; i < n; ++i)
        free(categories[i]);
    free(categories);
}

static void free_wrapper(ShimInstance *w)
{
    free(w->elementOf);
    free_categories(w->categories, w->nCategories);
    free(w->instanceName);
    free(w);
}

static void log_to_host(const fmi2CallbackFunctions *host, fmi2String instanceName,
                        fmi2Status status, fmi2String category, const char *text)
{
    char stack_buffer[1024];
    char *escaped = stack_buffer;
    size_t length, percents = 0, i, j;
    if (host == NULL || host->logger == NULL)
        return;
    if (text == NULL)
        text = "";
    length = strlen(text);
    for (i = 0; i < length; ++i)
        percents += text[i] == '%';
    if (length + percents + 1 > sizeof stack_buffer) {
        escaped = malloc(length + percents + 1);
        if (escaped == NULL) {
            host->logger(host->componentEnvironment, instanceName, status, category,
                         "(log message lost: out of memory)");
            return;
        }
    }
    for (i = 0, j = 0; i < length; ++i) {
        escaped[j++] = text[i];
        if (text[i] == '%')
            escaped[j++] = '%';
    }
    escaped[j] = '\0';
    host->logger(host->componentEnvironment, instanceName, status, category, escaped);
    if (escaped != stack_buffer)
        free(escaped);
}

/* Same rule as pythonfmu's PyLogger: on, and either no category list or the
 * message's category (pythonfmu uses "" / NULL for its own messages) listed. */
static int category_enabled(const ShimInstance *w, fmi2String category)
{
    size_t i;
    if (!w->loggingOn)
        return 0;
    if (w->nCategories == 0)
        return 1;
    if (category == NULL)
        category = "";
    for (i = 0; i < w->nCategories; ++i)
        if (strcmp(w->categories[i], category) == 0)
            return 1;
    return 0;
}

/* Variadic only to match fmi2CallbackLogger; pythonfmu never passes varargs
 * and its "format" is literal text (see the header comment). */
static void shim_logger(fmi2ComponentEnvironment env, fmi2String instanceName,
                        fmi2Status status, fmi2String category,
                        fmi2String message, ...)
{
    ShimInstance *w = (ShimInstance *)env;
    (void)instanceName; /* identical to w->instanceName, which outlives it */

    if (message == NULL)
        message = "";
    if (strncmp(message, PY_EXCEPTION_PREFIX, sizeof PY_EXCEPTION_PREFIX - 1) == 0) {
        w->pyExceptionLogged = 1;
        if (status == fmi2Fatal) {
            status = fmi2Error;
            category = "logStatusError";
        }
    }
    /* Warnings, errors and fatal errors always reach the host, logging on or off:
     * a model's warning (e.g. a violated design condition) is what the user must see. */
    if (status == fmi2Warning || status == fmi2Error || status == fmi2Fatal
        || category_enabled(w, category))
        log_to_host(&w->host, w->instanceName, status, category, message);
}

/* Only needed because componentEnvironment is replaced by the wrapper;
 * pythonfmu never runs asynchronously, but stay correct if it ever does. */
static void shim_step_finished(fmi2ComponentEnvironment env, fmi2Status status)
{
    ShimInstance *w = (ShimInstance *)env;
    w->host.stepFinished(w->host.componentEnvironment, status);
}

/* Copies first, frees last, so a failed copy leaves the old filter intact. */
static int set_log_filter(ShimInstance *w, fmi2Boolean loggingOn,
                          size_t nCategories, const fmi2String categories[])
{
    char **copy = NULL;
    size_t i;

    if (nCategories > 0) {
        if (categories == NULL)
            return 0;
        copy = (char **)calloc(nCategories, sizeof *copy);
        if (copy == NULL)
            return 0;
        for (i = 0; i < nCategories; ++i) {
            copy[i] = strdup(categories[i] ? categories[i] : "");
            if (copy[i] == NULL) {
                free_categories(copy, nCategories);
                return 0;
            }
        }
    }
    free_categories(w->categories, w->nCategories);
    w->categories = copy;
    w->nCategories = nCategories;
    w->loggingOn = loggingOn;
    return 1;
}

/* Returns NULL when the call must not reach pythonfmu; the caller then
 * returns fmi2Error.  The flag must describe the current call only. */
static ShimInstance *begin_call(fmi2Component c, const char *function)
{
    ShimInstance *w = (ShimInstance *)c;
    if (w == NULL)
        return NULL;
    if (w->retired) {
        char text[256];
        snprintf(text, sizeof text,
                 "%s: instance unusable after a Python exception "
                 "(pythonfmu released its Python objects); only "
                 "fmi2FreeInstance is possible", function);
        log_to_host(&w->host, w->instanceName, fmi2Error, "logStatusError", text);
        return NULL;
    }
    w->pyExceptionLogged = 0;
    return w;
}

static fmi2Status end_call(ShimInstance *w, fmi2Status status)
{
    if (status == fmi2Fatal && w->pyExceptionLogged) {
        w->retired = 1; /* see "After a Python exception the instance is retired" */
        return fmi2Error;
    }
    return status;
}

/* ---- Derivatives (see "Input and output derivatives" above) -------------- */

/* Keep in sync with robofmu/authoring/robot_fmu.py (DERIVATIVE_SHIFT) and
 * robomodels/holds.py (MAX_INPUT_ORDER). */
#define DERIVATIVE_SHIFT 28
#define PLAIN_VR_LIMIT (1u << DERIVATIVE_SHIFT)
#define MAX_DERIVATIVE_ORDER 2
#define STACK_REFERENCES 64

/* 1 if every value reference is a plain one (below the hidden range), else logs and returns 0. */
static int plain_references(ShimInstance *w, const char *function,
                            const fmi2ValueReference vr[], size_t nvr)
{
    size_t i;
    char text[256];
    for (i = 0; i < nvr; ++i) {
        if (vr[i] >= PLAIN_VR_LIMIT) {
            snprintf(text, sizeof text, "%s: unknown value reference %u", function, vr[i]);
            log_to_host(&w->host, w->instanceName, fmi2Error, "logStatusError", text);
            return 0;
        }
    }
    return 1;
}

/* 1 if a derivative call's references are plain and its orders 1 .. MAX_DERIVATIVE_ORDER,
 * else logs why and returns 0. */
static int derivative_call_usable(ShimInstance *w, const char *function,
                                  const fmi2ValueReference vr[], size_t nvr,
                                  const fmi2Integer order[])
{
    size_t i;
    char text[256];
    if (nvr > 0 && (vr == NULL || order == NULL)) {
        snprintf(text, sizeof text, "%s: no value references or orders given", function);
        log_to_host(&w->host, w->instanceName, fmi2Error, "logStatusError", text);
        return 0;
    }
    if (!plain_references(w, function, vr, nvr))
        return 0;
    for (i = 0; i < nvr; ++i) {
        if (order[i] < 1 || order[i] > MAX_DERIVATIVE_ORDER) {
            snprintf(text, sizeof text,
                     "%s: derivative order %d of value reference %u is not supported "
                     "(this FMU takes orders 1 to %d)", function, (int)order[i], vr[i],
                     MAX_DERIVATIVE_ORDER);
            log_to_host(&w->host, w->instanceName, fmi2Error, "logStatusError", text);
            return 0;
        }
    }
    return 1;
}

/* The hidden references of a derivative call in *out (the caller's stack buffer, or
 * malloc'ed when larger: the caller frees *out if it differs from stack).  Returns 0 after
 * logging why, when an order or a reference cannot be used. */
static int hidden_references(ShimInstance *w, const char *function,
                             const fmi2ValueReference vr[], size_t nvr,
                             const fmi2Integer order[], fmi2ValueReference stack[],
                             fmi2ValueReference **out)
{
    size_t i;
    if (!derivative_call_usable(w, function, vr, nvr, order))
        return 0;
    *out = nvr <= STACK_REFERENCES ? stack : (fmi2ValueReference *)malloc(nvr * sizeof **out);
    if (*out == NULL) {
        log_to_host(&w->host, w->instanceName, fmi2Error, "logStatusError", "FMI shim: out of memory");
        return 0;
    }
    for (i = 0; i < nvr; ++i)
        (*out)[i] = ((fmi2ValueReference)order[i] << DERIVATIVE_SHIFT) | vr[i];
    return 1;
}

/* fmi2SetRealInputDerivatives (values in `set`) or fmi2GetRealOutputDerivatives (into `get`)
 * as one fmi2SetReal / fmi2GetReal of the hidden references. */
static fmi2Status forward_derivatives(ShimInstance *w, const char *function,
                                      const fmi2ValueReference vr[], size_t nvr,
                                      const fmi2Integer order[], const fmi2Real set[],
                                      fmi2Real get[])
{
    fmi2ValueReference stack[STACK_REFERENCES], *hidden = NULL;
    fmi2Status status;
    if (!hidden_references(w, function, vr, nvr, order, stack, &hidden))
        return fmi2Error;
    status = end_call(w, set != NULL ? g_inner.SetReal(w->inner, hidden, nvr, set)
                                     : g_inner.GetReal(w->inner, hidden, nvr, get));
    if (hidden != stack)
        free(hidden);
    return status;
}

/* The model's input-derivative array (robofmu/authoring/robot_fmu.py, DERIVATIVE_BUFFER:
 * keep in sync): its address is the answer to fmi2GetReal of this hidden reference; in it, in
 * doubles, m, the value references of the m input elements, the highest order given for the
 * next step, the m first and the m second derivatives.  The model reads it at fmi2DoStep and
 * spends it there by setting the order to 0 (the derivatives are zeroed by the next first write);
 * fmi2Reset (a new Python instance, a new array) makes the shim ask again; the shim writes a usable fmi2SetRealInputDerivatives into it, so that the
 * call costs no Python call.  Anything else (a reference that is not an input's, a value that
 * is not finite) goes to the model through the hidden references, which names what is wrong.
 * After these: the m input values as last set (kept here from every fmi2SetReal; the model
 * writes them when it hands the array over and whenever it changes its inputs itself), the
 * step size and number of RK4 substeps the model announced (RobotFmu.rk4_step), a flag
 * "stages evaluated", a flag "inputs set here since the model last took them", and room for
 * MAX_STAGE_SUBSTEPS substeps' stage inputs (per substep the m values at its mid-point, then
 * the m at its end).
 * In step mode (after fmi2ExitInitializationMode, where the shim asks for the array) an
 * fmi2SetReal of inputs only does not reach Python: the values are kept here, the inputs'
 * derivatives reset (FMI 2.0: a new value resets them), and the model takes the values at its
 * next call, whichever (RobotFmu._take_inputs): a call into pythonfmu costs about 1 us, a
 * third of the calls of a Khelfi step are such sets.  At an fmi2DoStep of the announced size
 * with derivatives given, the shim evaluates the input polynomial at the RK4 stages itself
 * (evaluate_stages), so the model's step does no polynomial arithmetic in Python. */
#define DERIVATIVE_BUFFER (7u << DERIVATIVE_SHIFT)
#define MAX_INPUT_ELEMENTS 1000000
#define MAX_STAGE_SUBSTEPS 16 /* keep in sync with robot_fmu.py */

static void forget_derivative_buffer(ShimInstance *w)
{
    w->deferInputs = 0;
    free(w->elementOf);
    w->elementOf = NULL;
    w->elementSpan = w->nInputElements = 0;
    w->derivativeBuffer = NULL;
    w->derivativeBufferAsked = 0;
}

static void learn_derivative_buffer(ShimInstance *w)
{
    fmi2ValueReference ask = DERIVATIVE_BUFFER;
    fmi2Real address = 0.0;
    double *buffer, count;
    size_t n, j, span = 0;
    w->derivativeBufferAsked = 1;
    if (end_call(w, g_inner.GetReal(w->inner, &ask, 1, &address)) != fmi2OK)
        return;
    if (!(address > 0.0 && address < 9007199254740992.0) || address != floor(address))
        return; /* not an address a double holds exactly: Python handles every call */
    buffer = (double *)(uintptr_t)address;
    count = buffer[0];
    if (!(count >= 0.0 && count <= MAX_INPUT_ELEMENTS) || count != floor(count))
        return;
    n = (size_t)count;
    for (j = 0; j < n; ++j) {
        if (!(buffer[1 + j] >= 0.0 && buffer[1 + j] < PLAIN_VR_LIMIT))
            return;
        if ((size_t)buffer[1 + j] + 1 > span)
            span = (size_t)buffer[1 + j] + 1;
    }
    w->elementOf = (long *)malloc((span ? span : 1) * sizeof *w->elementOf);
    if (w->elementOf == NULL)
        return;
    for (j = 0; j < span; ++j)
        w->elementOf[j] = -1;
    for (j = 0; j < n; ++j)
        w->elementOf[(size_t)buffer[1 + j]] = (long)j;
    w->elementSpan = span;
    w->nInputElements = n;
    w->derivativeBuffer = buffer;
}

/* The input values of an fmi2SetReal, kept in the model's array; 1 if every reference was an
 * input's (then, in step mode, the set is complete here: see DERIVATIVE_BUFFER). */
static int keep_input_values(ShimInstance *w, const fmi2ValueReference vr[], size_t nvr,
                             const fmi2Real value[])
{
    double *buffer = w->derivativeBuffer;
    size_t i, n = w->nInputElements, only_inputs = 1;
    double *values = buffer + 2 + 3 * n, *d1 = buffer + 2 + n, *d2 = buffer + 2 + 2 * n;
    for (i = 0; i < nvr; ++i) {
        if (vr[i] < w->elementSpan && w->elementOf[vr[i]] >= 0)
            values[w->elementOf[vr[i]]] = value[i];
        else
            only_inputs = 0;
    }
    if (!only_inputs || !w->deferInputs || nvr == 0)
        return 0;
    if (buffer[1 + n] > 0.0) { /* a new value resets the input's derivatives (RobotFmu._reset_input_derivatives) */
        double order = 0.0;
        for (i = 0; i < nvr; ++i)
            d1[w->elementOf[vr[i]]] = d2[w->elementOf[vr[i]]] = 0.0;
        for (i = 0; i < n && order < 2.0; ++i)
            order = d2[i] != 0.0 ? 2.0 : d1[i] != 0.0 ? 1.0 : order;
        buffer[1 + n] = order;
    }
    buffer[5 + 4 * n] = 1.0;
    return 1;
}

/* Before an fmi2DoStep of size `step` with input derivatives: the input polynomial at the RK4
 * stages of the substeps the model announced for a step of that size, with the operations of
 * robomodels.integrate.rk4_driven in the same order (so the same bits: the build passes
 * -ffp-contract=off).  Nothing (0) when the model announced no such step, else the number of
 * substeps; after the step the input values are the last one's end (end_on_stages). */
static size_t evaluate_stages(ShimInstance *w, double step)
{
    double *buffer = w->derivativeBuffer;
    size_t n = w->nInputElements, count, k, i;
    const double *d1 = buffer + 2 + n, *d2 = buffer + 2 + 2 * n;
    double *values = buffer + 2 + 3 * n, *stages = buffer + 6 + 4 * n, *middle, *end;
    double announced = buffer[3 + 4 * n], second = buffer[1 + n] > 1.0, h, half, wm, we;
    if (!(announced >= 1.0 && announced <= MAX_STAGE_SUBSTEPS) || buffer[2 + 4 * n] != step)
        return 0;
    count = (size_t)announced;
    h = step / (double)count;
    half = 0.5 * h;
    for (k = 0; k < count; ++k) {
        wm = (double)k * h + half;
        we = (double)(k + 1) * h;
        middle = stages + 2 * k * n;
        end = middle + n;
        for (i = 0; i < n; ++i) {
            if (second) {
                middle[i] = values[i] + wm * (d1[i] + wm * (0.5 * d2[i]));
                end[i] = values[i] + we * (d1[i] + we * (0.5 * d2[i]));
            } else {
                middle[i] = values[i] + wm * d1[i];
                end[i] = values[i] + we * d1[i];
            }
        }
    }
    buffer[4 + 4 * n] = 1.0;
    return count;
}

/* After a step on `count` evaluated substeps that the model integrated on (it says so with the
 * flag at 2): its inputs are the last substep's end values (inputsEndOnPolynomial), and so are
 * the values kept here.  Not before the step: the model takes the values set before it (kept
 * here, perhaps not yet taken) at the step's start. */
static void end_on_stages(ShimInstance *w, size_t count)
{
    size_t n = w->nInputElements;
    double *buffer = w->derivativeBuffer;
    if (buffer[4 + 4 * n] == 2.0)
        memcpy(buffer + 2 + 3 * n, buffer + 6 + 4 * n + (2 * count - 1) * n, n * sizeof *buffer);
    buffer[4 + 4 * n] = 0.0;
}

/* Writes a usable fmi2SetRealInputDerivatives into the model's array; 0 (nothing written)
 * when the model must see the call (no array, or a reference or value it has to name). */
static int write_input_derivatives(ShimInstance *w, const fmi2ValueReference vr[], size_t nvr,
                                   const fmi2Integer order[], const fmi2Real value[])
{
    double *buffer = w->derivativeBuffer;
    size_t i, n = w->nInputElements;
    if (buffer == NULL)
        return 0;
    for (i = 0; i < nvr; ++i)
        if (vr[i] >= w->elementSpan || w->elementOf[vr[i]] < 0 || !isfinite(value[i]))
            return 0;
    if (buffer[1 + n] == 0.0) /* the first derivatives for this step: the last step's are spent */
        memset(buffer + 2 + n, 0, 2 * n * sizeof *buffer);
    for (i = 0; i < nvr; ++i) {
        buffer[(order[i] == 1 ? 2 + n : 2 + 2 * n) + (size_t)w->elementOf[vr[i]]] = value[i];
        if (order[i] > buffer[1 + n])
            buffer[1 + n] = order[i];
    }
    return 1;
}

/* ---- FMI 2.0 Co-Simulation API ------------------------------------------- */

/* Constants of the standard; answering them here also works before (or
 * without) the inner library being loadable. */
const char *fmi2GetTypesPlatform(void) { return "default"; }

const char *fmi2GetVersion(void) { return "2.0"; }

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType,
                              fmi2String fmuGUID, fmi2String fmuResourceLocation,
                              const fmi2CallbackFunctions *functions,
                              fmi2Boolean visible, fmi2Boolean loggingOn)
{
    ShimInstance *w;
    const char *name = instanceName ? instanceName : "";

    if (functions == NULL)
        return NULL; /* mandatory argument; nothing to report through */

    pthread_once(&g_load_once, load_inner);
    if (g_inner_handle == NULL) {
        log_to_host(functions, name, fmi2Fatal, "logStatusFatal", g_load_error);
        return NULL;
    }
    if (!guid_matches(functions, name, fmuGUID))
        return NULL;

    /* The wrapper must exist before the inner call: pythonfmu logs from
     * within fmi2Instantiate (e.g. a Python exception in the model's
     * __init__), and those messages are routed through the wrapper. */
    w = (ShimInstance *)calloc(1, sizeof *w);
    if (w == NULL || (w->instanceName = strdup(name)) == NULL) {
        free(w);
        log_to_host(functions, name, fmi2Fatal, "logStatusFatal",
                    "FMI shim: out of memory");
        return NULL;
    }
    w->loggingOn = loggingOn;
    memcpy(&w->host, functions, sizeof w->host);
    {
        /* Members are const per the standard, so build and copy. */
        fmi2CallbackFunctions fwd = {
            shim_logger, functions->allocateMemory, functions->freeMemory,
            functions->stepFinished ? shim_step_finished : NULL, w};
        memcpy(&w->forwarded, &fwd, sizeof fwd);
    }

    /* Debug logging forced on: see "How a Python exception is recognised". */
    w->inner = g_inner.Instantiate(instanceName, fmuType, fmuGUID,
                                   fmuResourceLocation, &w->forwarded, visible,
                                   fmi2True);
    if (w->inner == NULL) {
        free_wrapper(w); /* pythonfmu has already logged why */
        return NULL;
    }
    return w;
}

void fmi2FreeInstance(fmi2Component c)
{
    ShimInstance *w = (ShimInstance *)c;
    if (w == NULL)
        return;
    /* A retired inner component is leaked: freeing it would decref Python
     * objects a second time.  Otherwise it may still log: wrapper stays alive. */
    if (!w->retired)
        g_inner.FreeInstance(w->inner);
    free_wrapper(w);
}

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn,
                               size_t nCategories, const fmi2String categories[])
{
    ShimInstance *w = begin_call(c, __func__);
    if (w == NULL)
        return fmi2Error;
    if (!set_log_filter(w, loggingOn, nCategories, categories)) {
        log_to_host(&w->host, w->instanceName, fmi2Error, "logStatusError",
                    "FMI shim: invalid or unstorable logging categories");
        return fmi2Error;
    }
    /* pythonfmu's own filter stays wide open; the shim filters. */
    return end_call(w, g_inner.SetDebugLogging(w->inner, fmi2True, 0, NULL));
}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined,
                               fmi2Real tolerance, fmi2Real startTime,
                               fmi2Boolean stopTimeDefined, fmi2Real stopTime)
{
    ShimInstance *w = begin_call(c, __func__);
    if (w == NULL)
        return fmi2Error;
    return end_call(w, g_inner.SetupExperiment(w->inner, toleranceDefined,
                                               tolerance, startTime,
                                               stopTimeDefined, stopTime));
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c)
{
    ShimInstance *w = begin_call(c, __func__);
    if (w == NULL)
        return fmi2Error;
    return end_call(w, g_inner.EnterInitializationMode(w->inner));
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c)
{
    fmi2Status status;
    ShimInstance *w = begin_call(c, __func__);
    if (w == NULL)
        return fmi2Error;
    status = end_call(w, g_inner.ExitInitializationMode(w->inner));
    if (status <= fmi2Warning && !w->retired && g_model_array) {
        if (!w->derivativeBufferAsked)
            learn_derivative_buffer(w);
        w->deferInputs = w->derivativeBuffer != NULL && w->nInputElements > 0;
    }
    return status;
}

fmi2Status fmi2Terminate(fmi2Component c)
{
    ShimInstance *w = begin_call(c, __func__);
    if (w == NULL)
        return fmi2Error;
    w->deferInputs = 0;
    return end_call(w, g_inner.Terminate(w->inner));
}

fmi2Status fmi2Reset(fmi2Component c)
{
    ShimInstance *w = begin_call(c, __func__);
    if (w == NULL)
        return fmi2Error;
    /* pythonfmu's fmi2Reset makes a new Python instance of the model: its derivative array is a
     * new one (the old one is freed with the old instance), to be asked for again. */
    forget_derivative_buffer(w);
    return end_call(w, g_inner.Reset(w->inner));
}

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[],
                       size_t nvr, fmi2Real value[])
{
    ShimInstance *w = begin_call(c, __func__);
    if (w == NULL || !plain_references(w, __func__, vr, nvr))
        return fmi2Error;
    return end_call(w, g_inner.GetReal(w->inner, vr, nvr, value));
}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[],
                          size_t nvr, fmi2Integer value[])
{
    ShimInstance *w = begin_call(c, __func__);
    if (w == NULL)
        return fmi2Error;
    return end_call(w, g_inner.GetInteger(w->inner, vr, nvr, value));
}

fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[],
                          size_t nvr, fmi2Boolean value[])
{
    ShimInstance *w = begin_call(c, __func__);
    if (w == NULL)
        return fmi2Error;
    return end_call(w, g_inner.GetBoolean(w->inner, vr, nvr, value));
}

fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[],
                         size_t nvr, fmi2String value[])
{
    ShimInstance *w = begin_call(c, __func__);
    if (w == NULL)
        return fmi2Error;
    return end_call(w, g_inner.GetString(w->inner, vr, nvr, value));
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[],
                       size_t nvr, const fmi2Real value[])
{
    ShimInstance *w = begin_call(c, __func__);
    if (w == NULL || !plain_references(w, __func__, vr, nvr))
        return fmi2Error;
    if (w->derivativeBuffer != NULL && keep_input_values(w, vr, nvr, value))
        return fmi2OK;
    return end_call(w, g_inner.SetReal(w->inner, vr, nvr, value));
}

fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[],
                          size_t nvr, const fmi2Integer value[])
{
    ShimInstance *w = begin_call(c, __func__);
    if (w == NULL)
        return fmi2Error;
    return end_call(w, g_inner.SetInteger(w->inner, vr, nvr, value));
}

fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[],
                          size_t nvr, const fmi2Boolean value[])
{
    ShimInstance *w = begin_call(c, __func__);
    if (w == NULL)
        return fmi2Error;
    return end_call(w, g_inner.SetBoolean(w->inner, vr, nvr, value));
}

fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[],
                         size_t nvr, const fmi2String value[])
{
    ShimInstance *w = begin_call(c, __func__);
    if (w == NULL)
        return fmi2Error;
    return end_call(w, g_inner.SetString(w->inner, vr, nvr, value));
}

/* FMU states are opaque pythonfmu objects; they pass through untouched. */

fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *FMUstate)
{
    ShimInstance *w = begin_call(c, __func__);
    if (w == NULL)
        return fmi2Error;
    return end_call(w, g_inner.GetFMUstate(w->inner, FMUstate));
}

fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate FMUstate)
{
    ShimInstance *w = begin_call(c, __func__);
    if (w == NULL)
        return fmi2Error;
    return end_call(w, g_inner.SetFMUstate(w->inner, FMUstate));
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *FMUstate)
{
    ShimInstance *w = begin_call(c, __func__);
    if (w == NULL)
        return fmi2Error;
    return end_call(w, g_inner.FreeFMUstate(w->inner, FMUstate));
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate FMUstate,
                                      size_t *size)
{
    ShimInstance *w = begin_call(c, __func__);
    if (w == NULL)
        return fmi2Error;
    return end_call(w, g_inner.SerializedFMUstateSize(w->inner, FMUstate, size));
}

fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate FMUstate,
                                 fmi2Byte serializedState[], size_t size)
{
    ShimInstance *w = begin_call(c, __func__);
    if (w == NULL)
        return fmi2Error;
    return end_call(w, g_inner.SerializeFMUstate(w->inner, FMUstate,
                                                 serializedState, size));
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c,
                                   const fmi2Byte serializedState[],
                                   size_t size, fmi2FMUstate *FMUstate)
{
    ShimInstance *w = begin_call(c, __func__);
    if (w == NULL)
        return fmi2Error;
    return end_call(w, g_inner.DeSerializeFMUstate(w->inner, serializedState,
                                                   size, FMUstate));
}

fmi2Status fmi2GetDirectionalDerivative(fmi2Component c,
                                        const fmi2ValueReference vUnknown_ref[],
                                        size_t nUnknown,
                                        const fmi2ValueReference vKnown_ref[],
                                        size_t nKnown, const fmi2Real dvKnown[],
                                        fmi2Real dvUnknown[])
{
    ShimInstance *w = begin_call(c, __func__);
    if (w == NULL)
        return fmi2Error;
    return end_call(w, g_inner.GetDirectionalDerivative(
                           w->inner, vUnknown_ref, nUnknown, vKnown_ref, nKnown,
                           dvKnown, dvUnknown));
}

fmi2Status fmi2SetRealInputDerivatives(fmi2Component c,
                                       const fmi2ValueReference vr[], size_t nvr,
                                       const fmi2Integer order[],
                                       const fmi2Real value[])
{
    ShimInstance *w = begin_call(c, __func__);
    if (w == NULL || !derivative_call_usable(w, __func__, vr, nvr, order))
        return fmi2Error;
    if (!w->derivativeBufferAsked) {
        learn_derivative_buffer(w);
        if (w->retired)
            return fmi2Error;
    }
    if (write_input_derivatives(w, vr, nvr, order, value))
        return fmi2OK;
    return forward_derivatives(w, __func__, vr, nvr, order, value, NULL);
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c,
                                        const fmi2ValueReference vr[],
                                        size_t nvr, const fmi2Integer order[],
                                        fmi2Real value[])
{
    ShimInstance *w = begin_call(c, __func__);
    if (w == NULL)
        return fmi2Error;
    return forward_derivatives(w, __func__, vr, nvr, order, NULL, value);
}

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint,
                      fmi2Real communicationStepSize,
                      fmi2Boolean noSetFMUStatePriorToCurrentPoint)
{
    fmi2Status status;
    size_t staged = 0;
    ShimInstance *w = begin_call(c, __func__);
    if (w == NULL)
        return fmi2Error;
    if (w->derivativeBuffer != NULL && w->derivativeBuffer[1 + w->nInputElements] > 0.0)
        staged = evaluate_stages(w, communicationStepSize);
    status = end_call(w, g_inner.DoStep(w->inner, currentCommunicationPoint,
                                        communicationStepSize,
                                        noSetFMUStatePriorToCurrentPoint));
    if (staged && status <= fmi2Warning)
        end_on_stages(w, staged);
    return status;
}

fmi2Status fmi2CancelStep(fmi2Component c)
{
    ShimInstance *w = begin_call(c, __func__);
    if (w == NULL)
        return fmi2Error;
    return end_call(w, g_inner.CancelStep(w->inner));
}

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s,
                         fmi2Status *value)
{
    ShimInstance *w = begin_call(c, __func__);
    if (w == NULL)
        return fmi2Error;
    return end_call(w, g_inner.GetStatus(w->inner, s, value));
}

fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s,
                             fmi2Real *value)
{
    ShimInstance *w = begin_call(c, __func__);
    if (w == NULL)
        return fmi2Error;
    return end_call(w, g_inner.GetRealStatus(w->inner, s, value));
}

fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s,
                                fmi2Integer *value)
{
    ShimInstance *w = begin_call(c, __func__);
    if (w == NULL)
        return fmi2Error;
    return end_call(w, g_inner.GetIntegerStatus(w->inner, s, value));
}

fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s,
                                fmi2Boolean *value)
{
    ShimInstance *w = begin_call(c, __func__);
    if (w == NULL)
        return fmi2Error;
    return end_call(w, g_inner.GetBooleanStatus(w->inner, s, value));
}

fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s,
                               fmi2String *value)
{
    ShimInstance *w = begin_call(c, __func__);
    if (w == NULL)
        return fmi2Error;
    return end_call(w, g_inner.GetStringStatus(w->inner, s, value));
}
