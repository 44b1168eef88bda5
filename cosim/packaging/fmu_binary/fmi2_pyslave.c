/* fmi2_pyslave: the FMI 2.0 co-simulation binary of the project's Python FMUs.
 *
 * The FMU's Python side is a pythonfmu Fmi2Slave subclass (resources/<module>.py, the module
 * named in resources/slavemodule.txt); this library is what an importer loads and calls. It
 * replaces pythonfmu 0.7.0's native library, which was measured to crash hosts:
 *   - at process exit it releases its interpreter holder twice (a C++ static destructor, then an
 *     ELF destructor assigning to the destroyed shared_ptr): "free(): corrupted unsorted chunks"
 *     / "corrupted double-linked list" (exit 134) in C hosts and in Python processes;
 *   - in a C host it finalizes the interpreter at exit, after the static objects of extension
 *     libraries (casadi) are gone: their Python objects' destructors then crash (exit 139);
 *   - at every instantiation it releases a borrowed reference to the script module's globals.
 *
 * What this one does instead:
 *   - The interpreter: if none is running (a C host; libpython must be preloaded), the first
 *     fmi2Instantiate initializes one and releases its lock; it is never finalized (a process
 *     with numpy and casadi loaded cannot be finalized safely; the OS reclaims it at exit). In a
 *     Python host the host's interpreter is used. Every call takes the GIL (PyGILState_Ensure),
 *     so any thread may call.
 *   - fmi2Instantiate checks the importer's fmuGUID against the modelDescription's guid the
 *     build stored in resources/fmu_guid.txt (fmi2_common.c): another one fails it, logged.
 *   - Each instance: sys.path gets the resources folder first, the module is imported once (a
 *     normal import), the class named MODEL_IDENTIFIER is called with instance_name, resources
 *     and visible, as pythonfmu's does. Only owned references are released.
 *   - Calls map to the slave's methods (setup_experiment, enter/exit_initialization_mode,
 *     do_step, terminate, get_/set_real/integer/boolean/string). A Python exception makes the
 *     call return fmi2Error, with the exception logged (its traceback; only its message when the
 *     exception has the attribute fmi_plain_message); do_step returning False is fmi2Discard
 *     (pythonfmu's meaning; our slaves fail a step by raising: plant_models/fmi_failure.py).
 *     fmi2Reset builds a new slave object. FMU state functions are not supported (fmi2Error).
 *   - Messages the slave queued (slave.log -> log_queue) go to the importer's logger after every
 *     call; the text is passed as the format string, as pythonfmu does (the slaves escape '%'),
 *     because importers such as fmpy print it without formatting; this library's own messages
 *     go the same way with '%' doubled.
 *   - No Python object ever points into this library, so unloading it is safe.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <pthread.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"
#include "fmi2_common.h"  /* the resource URI's path; defined in fmi2_common.c, included below */

#ifndef MODEL_IDENTIFIER
#error "compile with -DMODEL_IDENTIFIER=Name (the Fmi2Slave subclass, = the FMU's model identifier)"
#endif
#define STR2(x) #x
#define STR(x) STR2(x)

typedef struct {
    char *name;
    char *resources;
    fmi2CallbackFunctions cb;
    int logging_on;
    int visible;
    PyObject *cls;      /* owned */
    PyObject *slave;    /* owned */
    PyObject *strings;  /* owned list: keeps the bytes returned by fmi2GetString alive */
} Instance;

static pthread_once_t py_once = PTHREAD_ONCE_INIT;
static int py_ready = 0;

static void start_python(void) {
    if (!Py_IsInitialized()) {
        Py_InitializeEx(0);  /* no signal handlers: the host owns them */
        PyRun_SimpleString("import sys\nif not getattr(sys, 'argv', None): sys.argv = ['']\n");
        PyEval_SaveThread(); /* release the GIL: every call takes it with PyGILState_Ensure */
    }
    py_ready = 1;
}

/* The logger's message is a printf format string, but many importers (fmpy) print it without
 * formatting: so a text of ours goes as the format itself with every '%' doubled (as_format 0);
 * the slave's queued messages are already escaped by the wrappers (as_format 1). */
static void emit(Instance *in, fmi2Status status, const char *category, const char *text, int as_format) {
    if (!in->cb.logger) return;
    if (!in->logging_on && status < fmi2Warning) return;
    if (as_format) {
        in->cb.logger(in->cb.componentEnvironment, in->name, status, category, text);
        return;
    }
    size_t n = 0;
    for (const char *p = text; *p; p++) n += (*p == '%') ? 2 : 1;
    char *escaped = malloc(n + 1), *o = escaped;
    if (!escaped) return;
    for (const char *p = text; *p; p++) {
        *o++ = *p;
        if (*p == '%') *o++ = '%';
    }
    *o = 0;
    in->cb.logger(in->cb.componentEnvironment, in->name, status, category, escaped);
    free(escaped);
}

/* Forward the slave's queued messages (LogMsg: status, category, msg) and empty the queue. */
static void flush_log(Instance *in) {
    if (!in->slave) return;
    PyObject *queue = PyObject_GetAttrString(in->slave, "log_queue");
    if (!queue) { PyErr_Clear(); return; }
    if (PyList_Check(queue)) {
        Py_ssize_t n = PyList_Size(queue);
        for (Py_ssize_t i = 0; i < n; i++) {
            PyObject *m = PyList_GetItem(queue, i); /* borrowed */
            PyObject *st = PyObject_GetAttrString(m, "status");
            PyObject *cat = PyObject_GetAttrString(m, "category");
            PyObject *msg = PyObject_GetAttrString(m, "msg");
            PyObject *cat_s = cat && cat != Py_None ? PyObject_Str(cat) : NULL;
            PyObject *msg_s = msg ? PyObject_Str(msg) : NULL;
            long status = st ? PyLong_AsLong(st) : fmi2OK;
            if (PyErr_Occurred()) { PyErr_Clear(); status = fmi2OK; }
            const char *c = cat_s ? PyUnicode_AsUTF8(cat_s) : "";
            const char *t = msg_s ? PyUnicode_AsUTF8(msg_s) : "";
            if (PyErr_Occurred()) { PyErr_Clear(); }
            emit(in, (fmi2Status)status, c ? c : "", t ? t : "", 1);
            Py_XDECREF(st); Py_XDECREF(cat); Py_XDECREF(msg); Py_XDECREF(cat_s); Py_XDECREF(msg_s);
        }
        PyList_SetSlice(queue, 0, n, NULL);
    }
    Py_DECREF(queue);
}

/* Log the pending Python exception (type, message and traceback) as an error and clear it. */
static void log_exception(Instance *in, const char *where) {
    PyObject *type, *value, *tb;
    PyErr_Fetch(&type, &value, &tb);
    PyErr_NormalizeException(&type, &value, &tb);
    PyObject *text = NULL;
    /* An exception that is a message for the user (fmi_plain_message) is logged as its text;
     * any other (a bug) with its traceback. */
    int plain = value && PyObject_HasAttrString(value, "fmi_plain_message");
    PyObject *tbmod = plain ? NULL : PyImport_ImportModule("traceback");
    if (tbmod) {
        PyObject *lines = PyObject_CallMethod(tbmod, "format_exception", "OOO", type ? type : Py_None,
                                              value ? value : Py_None, tb ? tb : Py_None);
        if (lines) {
            PyObject *sep = PyUnicode_FromString("");
            text = PyUnicode_Join(sep, lines);
            Py_DECREF(sep);
            Py_DECREF(lines);
        }
        Py_DECREF(tbmod);
    }
    if (!text && value) text = PyObject_Str(value);
    PyErr_Clear();
    const char *t = text ? PyUnicode_AsUTF8(text) : NULL;
    PyErr_Clear();
    char head[256];
    if (plain) snprintf(head, sizeof head, "%s", where);
    else snprintf(head, sizeof head, "%s raised", where);
    size_t len = strlen(head) + (t ? strlen(t) : 0) + 3;
    char *msg = malloc(len);
    if (msg) {
        snprintf(msg, len, "%s: %s", head, t ? t : "(no message)");
        emit(in, fmi2Error, "logStatusError", msg, 0);
        free(msg);
    }
    Py_XDECREF(text); Py_XDECREF(type); Py_XDECREF(value); Py_XDECREF(tb);
}

static int make_slave(Instance *in) {
    Py_CLEAR(in->slave);
    PyObject *kwargs = Py_BuildValue("{s:s,s:s,s:O}", "instance_name", in->name, "resources", in->resources,
                                     "visible", in->visible ? Py_True : Py_False);
    PyObject *args = PyTuple_New(0);
    in->slave = kwargs && args ? PyObject_Call(in->cls, args, kwargs) : NULL;
    Py_XDECREF(args);
    Py_XDECREF(kwargs);
    if (!in->slave) { log_exception(in, STR(MODEL_IDENTIFIER) "()"); return 0; }
    flush_log(in);
    return 1;
}

static void free_instance(Instance *in) {
    if (!in) return;
    if (py_ready) {
        PyGILState_STATE g = PyGILState_Ensure();
        Py_CLEAR(in->slave);
        Py_CLEAR(in->cls);
        Py_CLEAR(in->strings);
        PyGILState_Release(g);
    }
    free(in->name);
    free(in->resources);
    free(in);
}

/* --- the FMI 2.0 co-simulation interface ------------------------------------------------------- */

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String guid,
                              fmi2String resourceLocation, const fmi2CallbackFunctions *functions,
                              fmi2Boolean visible, fmi2Boolean loggingOn) {
    Instance *in = calloc(1, sizeof *in);
    if (!in) return NULL;
    in->name = strdup(instanceName ? instanceName : STR(MODEL_IDENTIFIER));
    in->resources = fmi2_path_from_uri(resourceLocation);
    if (functions) in->cb = *functions;
    in->logging_on = loggingOn;
    in->visible = visible;
    if (!in->name || !in->resources) { free_instance(in); return NULL; }
    if (fmuType != fmi2CoSimulation) {
        emit(in, fmi2Error, "logStatusError", "fmi2Instantiate: only co-simulation is supported", 0);
        free_instance(in);
        return NULL;
    }
    char mismatch[1024];
    if (!fmi2_guid_matches(in->resources, guid, mismatch, sizeof mismatch)) {
        emit(in, fmi2Error, "logStatusError", mismatch, 0);
        free_instance(in);
        return NULL;
    }
    pthread_once(&py_once, start_python);
    PyGILState_STATE g = PyGILState_Ensure();
    int ok = 0;
    PyObject *sys_path = PySys_GetObject("path"); /* borrowed */
    PyObject *dir = PyUnicode_DecodeFSDefault(in->resources);
    if (sys_path && dir) {
        int present = PySequence_Contains(sys_path, dir);
        if (present == 0) PyList_Insert(sys_path, 0, dir);
    }
    Py_XDECREF(dir);
    char path[4096];
    snprintf(path, sizeof path, "%s/slavemodule.txt", in->resources);
    FILE *fp = fopen(path, "r");
    char module[512] = "";
    if (fp) {
        if (!fgets(module, sizeof module, fp)) module[0] = 0;
        fclose(fp);
        module[strcspn(module, "\r\n")] = 0;
    }
    if (!module[0]) {
        emit(in, fmi2Error, "logStatusError", "fmi2Instantiate: resources/slavemodule.txt missing or empty", 0);
    } else {
        PyObject *mod = PyImport_ImportModule(module);
        if (!mod) log_exception(in, "import of the slave module");
        else {
            in->cls = PyObject_GetAttrString(mod, STR(MODEL_IDENTIFIER));
            Py_DECREF(mod);
            if (!in->cls) log_exception(in, "the slave class " STR(MODEL_IDENTIFIER));
            else ok = make_slave(in);
        }
    }
    if (ok) in->strings = PyList_New(0);
    PyGILState_Release(g);
    if (!ok) { free_instance(in); return NULL; }
    return in;
}

void fmi2FreeInstance(fmi2Component c) { free_instance((Instance *)c); }

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t n, const fmi2String categories[]) {
    (void)n; (void)categories;
    if (!c) return fmi2Error;
    ((Instance *)c)->logging_on = loggingOn;
    return fmi2OK;
}

/* Call slave.<method>(*args); returns the result (new reference) or NULL after logging. */
static PyObject *call(Instance *in, const char *method, PyObject *args) {
    PyObject *f = PyObject_GetAttrString(in->slave, method);
    PyObject *r = f ? PyObject_CallObject(f, args) : NULL;
    Py_XDECREF(f);
    PyObject *type = NULL, *value = NULL, *tb = NULL;
    if (!r) PyErr_Fetch(&type, &value, &tb);  /* flushing the log must not see it pending */
    flush_log(in);                             /* what the slave logged comes first */
    if (!r) {
        PyErr_Restore(type, value, tb);
        log_exception(in, method);
    }
    return r;
}

static fmi2Status simple(fmi2Component c, const char *method, PyObject *(*make_args)(void *), void *data) {
    Instance *in = (Instance *)c;
    if (!in || !in->slave) return fmi2Error;
    PyGILState_STATE g = PyGILState_Ensure();
    PyObject *args = make_args ? make_args(data) : NULL;
    PyObject *r = call(in, method, args);
    Py_XDECREF(args);
    Py_XDECREF(r);
    PyGILState_Release(g);
    return r ? fmi2OK : fmi2Error;
}

typedef struct { fmi2Boolean tol_defined; fmi2Real tol; fmi2Real start; fmi2Boolean stop_defined; fmi2Real stop; } Setup;

static PyObject *setup_args(void *p) {
    Setup *s = p;
    PyObject *stop = s->stop_defined ? PyFloat_FromDouble(s->stop) : (Py_INCREF(Py_None), Py_None);
    PyObject *tol = s->tol_defined ? PyFloat_FromDouble(s->tol) : (Py_INCREF(Py_None), Py_None);
    PyObject *args = Py_BuildValue("(dNN)", s->start, stop, tol);
    return args;
}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined, fmi2Real tolerance,
                               fmi2Real startTime, fmi2Boolean stopTimeDefined, fmi2Real stopTime) {
    Setup s = {toleranceDefined, tolerance, startTime, stopTimeDefined, stopTime};
    return simple(c, "setup_experiment", setup_args, &s);
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) { return simple(c, "enter_initialization_mode", NULL, NULL); }
fmi2Status fmi2ExitInitializationMode(fmi2Component c) { return simple(c, "exit_initialization_mode", NULL, NULL); }
fmi2Status fmi2Terminate(fmi2Component c) { return simple(c, "terminate", NULL, NULL); }

fmi2Status fmi2Reset(fmi2Component c) {
    Instance *in = (Instance *)c;
    if (!in || !in->cls) return fmi2Error;
    PyGILState_STATE g = PyGILState_Ensure();
    int ok = make_slave(in);
    PyGILState_Release(g);
    return ok ? fmi2OK : fmi2Error;
}

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real t, fmi2Real h, fmi2Boolean noSetFMUStatePriorToCurrentPoint) {
    (void)noSetFMUStatePriorToCurrentPoint;
    Instance *in = (Instance *)c;
    if (!in || !in->slave) return fmi2Error;
    PyGILState_STATE g = PyGILState_Ensure();
    PyObject *args = Py_BuildValue("(dd)", t, h);
    PyObject *r = args ? call(in, "do_step", args) : NULL;
    fmi2Status status = fmi2Error;
    if (r) {
        int truth = PyObject_IsTrue(r);
        /* False: pythonfmu's fmi2Discard ("the slave computed successfully only a subinterval of
         * the communication step", FMI 2.0.4 fmi2DoStep). None of our slaves returns it: a step
         * that computed nothing raises (fmi2Error above, plant_models/fmi_failure.py). */
        status = truth > 0 ? fmi2OK : fmi2Discard;
        if (truth < 0) { log_exception(in, "do_step's result"); status = fmi2Error; }
    }
    Py_XDECREF(args);
    Py_XDECREF(r);
    PyGILState_Release(g);
    return status;
}

fmi2Status fmi2CancelStep(fmi2Component c) { (void)c; return fmi2Error; }

static PyObject *vr_list(const fmi2ValueReference vr[], size_t n) {
    PyObject *l = PyList_New((Py_ssize_t)n);
    for (size_t i = 0; l && i < n; i++) PyList_SET_ITEM(l, (Py_ssize_t)i, PyLong_FromUnsignedLong(vr[i]));
    return l;
}

/* values = slave.get_<kind>(vrs); each item converted by `store`. */
static fmi2Status get(fmi2Component c, const char *method, const fmi2ValueReference vr[], size_t n,
                      int (*store)(Instance *, PyObject *, size_t, void *), void *out) {
    Instance *in = (Instance *)c;
    if (!in || !in->slave) return fmi2Error;
    if (n == 0) return fmi2OK;
    PyGILState_STATE g = PyGILState_Ensure();
    PyObject *vrs = vr_list(vr, n);
    PyObject *args = vrs ? PyTuple_Pack(1, vrs) : NULL;
    PyObject *r = args ? call(in, method, args) : NULL;
    fmi2Status status = fmi2Error;
    if (r) {
        PyObject *seq = PySequence_Fast(r, "expected a list of values");
        if (seq && (size_t)PySequence_Fast_GET_SIZE(seq) == n) {
            status = fmi2OK;
            for (size_t i = 0; i < n; i++)
                if (!store(in, PySequence_Fast_GET_ITEM(seq, (Py_ssize_t)i), i, out)) { status = fmi2Error; break; }
            if (status != fmi2OK) log_exception(in, method);
        } else {
            if (!seq) log_exception(in, method);
            else emit(in, fmi2Error, "logStatusError", "a getter returned the wrong number of values", 0);
        }
        Py_XDECREF(seq);
    }
    Py_XDECREF(r); Py_XDECREF(args); Py_XDECREF(vrs);
    PyGILState_Release(g);
    return status;
}

static int store_real(Instance *in, PyObject *v, size_t i, void *out) {
    (void)in;
    double d = PyFloat_AsDouble(v);
    if (d == -1.0 && PyErr_Occurred()) return 0;
    ((fmi2Real *)out)[i] = d;
    return 1;
}
static int store_int(Instance *in, PyObject *v, size_t i, void *out) {
    (void)in;
    long x = PyLong_AsLong(v);
    if (x == -1 && PyErr_Occurred()) return 0;
    ((fmi2Integer *)out)[i] = (fmi2Integer)x;
    return 1;
}
static int store_bool(Instance *in, PyObject *v, size_t i, void *out) {
    (void)in;
    int t = PyObject_IsTrue(v);
    if (t < 0) return 0;
    ((fmi2Boolean *)out)[i] = t ? fmi2True : fmi2False;
    return 1;
}
static int store_string(Instance *in, PyObject *v, size_t i, void *out) {
    PyObject *s = PyObject_Str(v);
    PyObject *b = s ? PyUnicode_AsEncodedString(s, "utf-8", "replace") : NULL;
    Py_XDECREF(s);
    if (!b) return 0;
    PyList_Append(in->strings, b); /* alive until the next fmi2GetString */
    ((fmi2String *)out)[i] = PyBytes_AsString(b);
    Py_DECREF(b);
    return 1;
}

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Real v[]) {
    return get(c, "get_real", vr, n, store_real, v);
}
fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Integer v[]) {
    return get(c, "get_integer", vr, n, store_int, v);
}
fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Boolean v[]) {
    return get(c, "get_boolean", vr, n, store_bool, v);
}
fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2String v[]) {
    Instance *in = (Instance *)c;
    if (in && in->strings) {
        PyGILState_STATE g = PyGILState_Ensure();
        PyList_SetSlice(in->strings, 0, PyList_Size(in->strings), NULL);
        PyGILState_Release(g);
    }
    return get(c, "get_string", vr, n, store_string, v);
}

/* slave.set_<kind>(vrs, values), values built by `item`. */
static fmi2Status set(fmi2Component c, const char *method, const fmi2ValueReference vr[], size_t n,
                      PyObject *(*item)(const void *, size_t), const void *values) {
    Instance *in = (Instance *)c;
    if (!in || !in->slave) return fmi2Error;
    if (n == 0) return fmi2OK;
    PyGILState_STATE g = PyGILState_Ensure();
    PyObject *vrs = vr_list(vr, n);
    PyObject *vals = PyList_New((Py_ssize_t)n);
    for (size_t i = 0; vals && i < n; i++) PyList_SET_ITEM(vals, (Py_ssize_t)i, item(values, i));
    PyObject *args = vrs && vals ? PyTuple_Pack(2, vrs, vals) : NULL;
    PyObject *r = args ? call(in, method, args) : NULL;
    Py_XDECREF(r); Py_XDECREF(args); Py_XDECREF(vrs); Py_XDECREF(vals);
    PyGILState_Release(g);
    return r ? fmi2OK : fmi2Error;
}

static PyObject *real_item(const void *v, size_t i) { return PyFloat_FromDouble(((const fmi2Real *)v)[i]); }
static PyObject *int_item(const void *v, size_t i) { return PyLong_FromLong(((const fmi2Integer *)v)[i]); }
static PyObject *bool_item(const void *v, size_t i) { return PyBool_FromLong(((const fmi2Boolean *)v)[i] != 0); }
static PyObject *string_item(const void *v, size_t i) {
    const char *s = ((const fmi2String *)v)[i];
    return PyUnicode_DecodeUTF8(s ? s : "", (Py_ssize_t)strlen(s ? s : ""), "replace");
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Real v[]) {
    return set(c, "set_real", vr, n, real_item, v);
}
fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer v[]) {
    return set(c, "set_integer", vr, n, int_item, v);
}
fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Boolean v[]) {
    return set(c, "set_boolean", vr, n, bool_item, v);
}
fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2String v[]) {
    return set(c, "set_string", vr, n, string_item, v);
}

/* --- shared with the native controller: the resource URI's path, and what is not supported ---- */
#include "fmi2_common.c"
