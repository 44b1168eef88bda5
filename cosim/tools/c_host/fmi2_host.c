/* fmi2_host: a small FMI 2.0 co-simulation importer in C, for testing FMUs outside Python.
 *
 * It loads one or more FMUs' shared libraries (dlopen; on Windows LoadLibrary), instantiates them, and steps them
 * with a fixed communication step, the way the project's fmpy master does (cosim/core/master.py):
 *
 *   instantiate all (in plan order); set the plan's start values; setupExperiment and
 *   enterInitializationMode for each; read every output; then for each FMU in order:
 *   (Gauss-Seidel only) set its inputs from the latest outputs, exitInitializationMode, read its
 *   outputs. Row 0 of the output CSV is written here.
 *   Each step k (t_k = k * h from the counter): for each FMU in order, set its inputs (Gauss-
 *   Seidel: the latest outputs; Jacobi: the outputs of the end of step k-1, zero before the first
 *   step unless exchange_after_init is 1, which hands over the outputs of initialization),
 *   doStep(t_k, h), read its outputs. Row k+1 is written after the step.
 *   At the end: an optional extra step of size final_step (an importer's rounding of the last
 *   step), then terminate, freeInstance and dlclose every FMU, and return.
 *
 * Inputs not connected to another FMU may come from a CSV file (one header line, then row 0 =
 * the values set before exitInitializationMode, row k+1 = the values set before step k).
 *
 * Usage: fmi2_host PLAN
 * PLAN is a text file of tab-separated lines (written by cosim/tools/c_host/__init__.py):
 *   fmu        NAME  LIBRARY.so  MODEL_IDENTIFIER  GUID  RESOURCE_URI
 *   start      FMU_INDEX  TYPE  VR  VALUE          TYPE: R, I, B or S
 *   connect    SRC_INDEX  TYPE  VR  DST_INDEX  VR  (same type at both ends)
 *   input      DST_INDEX  TYPE  VR  CSV_COLUMN     (0-based column of the inputs CSV)
 *   output     FMU_INDEX  TYPE  VR  LABEL
 *   step       H
 *   steps      N
 *   stop_time  T
 *   coupling   gauss-seidel | jacobi
 *   exchange_after_init  0 | 1
 *   final_step H2        (optional; 0 = none)
 *   realtime   0 | 1     (optional; 1: step k starts no earlier than t0 + k * h on the wall clock)
 *   inputs     PATH      (optional)
 *   outputs    PATH
 *   init_outputs PATH    (optional: the outputs read after enterInitializationMode, what the
 *                         first exitInitializationMode's inputs are set from; one row, time 0)
 *
 * Exit code: the first status other than fmi2OK any FMI call returned (1 warning, 2 discard,
 * 3 error, 4 fatal, 5 pending), 0 if every call returned fmi2OK, 10 for a host error (bad plan,
 * a library or function not found, instantiate returning NULL). The run stops at the first
 * status above fmi2Warning; the rows written so far stay in the output CSV.
 */
#define _GNU_SOURCE
#include <errno.h>
#include <time.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#ifdef _WIN32
#include <windows.h>
#else
#include <dlfcn.h>
#endif

#include "fmi2Functions.h"

/* The platform's library loader and clock: dlopen and CLOCK_MONOTONIC, or on Windows
 * LoadLibrary and the performance counter. */
#ifdef _WIN32
static void *open_library(const char *path) { return (void *)LoadLibraryA(path); }
static void *library_symbol(void *lib, const char *name) { return (void *)GetProcAddress((HMODULE)lib, name); }
static void close_library(void *lib) { FreeLibrary((HMODULE)lib); }
static const char *library_error(void) {
    static char text[64];
    snprintf(text, sizeof text, "Windows error %lu", (unsigned long)GetLastError());
    return text;
}
static double monotonic_s(void) {
    LARGE_INTEGER count, frequency;
    QueryPerformanceCounter(&count);
    QueryPerformanceFrequency(&frequency);
    return (double)count.QuadPart / (double)frequency.QuadPart;
}
static void sleep_until_s(double at) {  /* Sleep's millisecond steps, then yield until due */
    for (double left = at - monotonic_s(); left > 0.0; left = at - monotonic_s())
        Sleep(left > 0.002 ? (DWORD)((left - 0.001) * 1e3) : 0);
}
#else
static void *open_library(const char *path) { return dlopen(path, RTLD_NOW | RTLD_LOCAL); }
static void *library_symbol(void *lib, const char *name) { return dlsym(lib, name); }
static void close_library(void *lib) { dlclose(lib); }
static const char *library_error(void) { return dlerror(); }
static double monotonic_s(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + (double)ts.tv_nsec * 1e-9;
}
static void sleep_until_s(double at) {  /* an absolute deadline: no drift */
    struct timespec due = {(time_t)at, (long)((at - (double)(time_t)at) * 1e9)};
    while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &due, NULL) == EINTR) {}
}
#endif

#define MAX_FMUS 8
#define HOST_ERROR 10

typedef struct {
    char name[128];
    void *lib;
    fmi2Component c;
    fmi2InstantiateTYPE *instantiate;
    fmi2FreeInstanceTYPE *freeInstance;
    fmi2SetupExperimentTYPE *setupExperiment;
    fmi2EnterInitializationModeTYPE *enterInit;
    fmi2ExitInitializationModeTYPE *exitInit;
    fmi2TerminateTYPE *terminate;
    fmi2DoStepTYPE *doStep;
    fmi2GetRealTYPE *getReal;
    fmi2SetRealTYPE *setReal;
    fmi2GetIntegerTYPE *getInteger;
    fmi2SetIntegerTYPE *setInteger;
    fmi2GetBooleanTYPE *getBoolean;
    fmi2SetBooleanTYPE *setBoolean;
    fmi2GetStringTYPE *getString;
    fmi2SetStringTYPE *setString;
} Fmu;

/* One scalar: an FMU's variable and its current value (as double, int or string). */
typedef struct {
    int fmu;
    char type;
    fmi2ValueReference vr;
    double r;
    int i;
    char *s;
    int column;  /* input: CSV column; output: -1 */
    int source;  /* connection target: index of the source slot in outputs[] */
} Slot;

static Fmu fmus[MAX_FMUS];
static int n_fmus = 0;
static Slot *outputs = NULL, *inputs = NULL, *starts = NULL;
static int n_outputs = 0, n_inputs = 0, n_starts = 0;
static char **labels = NULL;
static double step_h = 0.0, stop_time = 0.0, final_step = 0.0;
static long n_steps = 0;
static int jacobi = 0, exchange_after_init = 0, realtime = 0;
static char inputs_path[4096] = "", outputs_path[4096] = "", init_outputs_path[4096] = "";
static int first_status = fmi2OK;

static void die(const char *fmt, ...) {
    va_list ap;
    va_start(ap, fmt);
    fprintf(stderr, "fmi2_host: ");
    vfprintf(stderr, fmt, ap);
    fprintf(stderr, "\n");
    va_end(ap);
    exit(HOST_ERROR);
}

static const char *status_name(int s) {
    static const char *names[] = {"OK", "Warning", "Discard", "Error", "Fatal", "Pending"};
    return (s >= 0 && s <= 5) ? names[s] : "?";
}

/* FMI passes the message as a printf format string with its arguments. */
static void logger(fmi2ComponentEnvironment env, fmi2String instance, fmi2Status status,
                   fmi2String category, fmi2String message, ...) {
    (void)env;
    va_list ap;
    va_start(ap, message);
    fprintf(stderr, "[%s] [%s] [%s] ", instance ? instance : "?", status_name(status),
            category ? category : "");
    vfprintf(stderr, message, ap);
    fprintf(stderr, "\n");
    fflush(stderr);
    va_end(ap);
}

/* Records the first non-OK status; returns 1 when the run must stop (above fmi2Warning). */
static int check(int fmu, const char *function, fmi2Status status) {
    if (status != fmi2OK) {
        fprintf(stderr, "fmi2_host: %s: %s returned fmi2%s\n", fmus[fmu].name, function, status_name(status));
        if (first_status == fmi2OK) first_status = status;
    }
    return status > fmi2Warning;
}

static void *symbol(Fmu *f, const char *name) {
    void *p = library_symbol(f->lib, name);
    if (!p) die("%s: function %s not found: %s", f->name, name, library_error());
    return p;
}

static void load(Fmu *f, const char *library) {
    f->lib = open_library(library);
    if (!f->lib) die("%s: cannot load %s: %s", f->name, library, library_error());
    f->instantiate = symbol(f, "fmi2Instantiate");
    f->freeInstance = symbol(f, "fmi2FreeInstance");
    f->setupExperiment = symbol(f, "fmi2SetupExperiment");
    f->enterInit = symbol(f, "fmi2EnterInitializationMode");
    f->exitInit = symbol(f, "fmi2ExitInitializationMode");
    f->terminate = symbol(f, "fmi2Terminate");
    f->doStep = symbol(f, "fmi2DoStep");
    f->getReal = symbol(f, "fmi2GetReal");
    f->setReal = symbol(f, "fmi2SetReal");
    f->getInteger = symbol(f, "fmi2GetInteger");
    f->setInteger = symbol(f, "fmi2SetInteger");
    f->getBoolean = symbol(f, "fmi2GetBoolean");
    f->setBoolean = symbol(f, "fmi2SetBoolean");
    f->getString = symbol(f, "fmi2GetString");
    f->setString = symbol(f, "fmi2SetString");
}

static char *dup_string(const char *s) {
    char *d = strdup(s ? s : "");
    if (!d) die("out of memory");
    return d;
}

static Slot *grow(Slot **array, int *n) {
    *array = realloc(*array, sizeof(Slot) * (size_t)(*n + 1));
    if (!*array) die("out of memory");
    Slot *s = &(*array)[(*n)++];
    memset(s, 0, sizeof(*s));
    s->column = -1;
    s->source = -1;
    return s;
}

static int fmu_index(const char *text, int line) {
    int k = atoi(text);
    if (k < 0 || k >= n_fmus) die("plan line %d: FMU index %s: expected 0..%d", line, text, n_fmus - 1);
    return k;
}

static char type_of(const char *text, int line) {
    if (strlen(text) != 1 || !strchr("RIBS", text[0]))
        die("plan line %d: type %s: expected R, I, B or S", line, text);
    return text[0];
}

static void read_plan(const char *path) {
    FILE *fp = fopen(path, "r");
    if (!fp) die("cannot open plan %s", path);
    char buf[16384];
    int line = 0;
    while (fgets(buf, sizeof buf, fp)) {
        line++;
        buf[strcspn(buf, "\r\n")] = 0;
        if (!buf[0] || buf[0] == '#') continue;
        char *tok[8] = {0};
        int n = 0;
        for (char *save = NULL, *t = strtok_r(buf, "\t", &save); t && n < 8; t = strtok_r(NULL, "\t", &save))
            tok[n++] = t;
        const char *key = tok[0];
        if (!strcmp(key, "fmu") && n == 6) {
            if (n_fmus == MAX_FMUS) die("plan line %d: more than %d FMUs", line, MAX_FMUS);
            Fmu *f = &fmus[n_fmus++];
            snprintf(f->name, sizeof f->name, "%s", tok[1]);
            load(f, tok[2]);
            fmi2CallbackFunctions *cb = calloc(1, sizeof *cb);
            cb->logger = logger;
            cb->allocateMemory = calloc;
            cb->freeMemory = free;
            f->c = f->instantiate(tok[1], fmi2CoSimulation, tok[4], tok[5], cb, fmi2False, fmi2True);
            if (!f->c) die("%s: fmi2Instantiate returned NULL", f->name);
            (void)tok[3];
        } else if (!strcmp(key, "start") && n == 5) {
            Slot *s = grow(&starts, &n_starts);
            s->fmu = fmu_index(tok[1], line);
            s->type = type_of(tok[2], line);
            s->vr = (fmi2ValueReference)strtoul(tok[3], NULL, 10);
            s->r = strtod(tok[4], NULL);
            s->i = atoi(tok[4]);
            s->s = dup_string(tok[4]);
        } else if (!strcmp(key, "connect") && n == 6) {
            /* the source becomes an output slot (shared if already listed), the target an input */
            int src = fmu_index(tok[1], line);
            char type = type_of(tok[2], line);
            fmi2ValueReference vr = (fmi2ValueReference)strtoul(tok[3], NULL, 10);
            int found = -1;
            for (int k = 0; k < n_outputs; k++)
                if (outputs[k].fmu == src && outputs[k].type == type && outputs[k].vr == vr) found = k;
            if (found < 0) {
                Slot *o = grow(&outputs, &n_outputs);
                o->fmu = src;
                o->type = type;
                o->vr = vr;
                labels = realloc(labels, sizeof(char *) * (size_t)n_outputs);
                labels[n_outputs - 1] = NULL;  /* not logged */
                found = n_outputs - 1;
            }
            Slot *in = grow(&inputs, &n_inputs);
            in->fmu = fmu_index(tok[4], line);
            in->type = type;
            in->vr = (fmi2ValueReference)strtoul(tok[5], NULL, 10);
            in->source = found;
        } else if (!strcmp(key, "input") && n == 5) {
            Slot *in = grow(&inputs, &n_inputs);
            in->fmu = fmu_index(tok[1], line);
            in->type = type_of(tok[2], line);
            in->vr = (fmi2ValueReference)strtoul(tok[3], NULL, 10);
            in->column = atoi(tok[4]);
        } else if (!strcmp(key, "output") && n == 5) {
            Slot *o = grow(&outputs, &n_outputs);
            o->fmu = fmu_index(tok[1], line);
            o->type = type_of(tok[2], line);
            o->vr = (fmi2ValueReference)strtoul(tok[3], NULL, 10);
            labels = realloc(labels, sizeof(char *) * (size_t)n_outputs);
            labels[n_outputs - 1] = dup_string(tok[4]);
        } else if (!strcmp(key, "step") && n == 2) {
            step_h = strtod(tok[1], NULL);
        } else if (!strcmp(key, "steps") && n == 2) {
            n_steps = atol(tok[1]);
        } else if (!strcmp(key, "stop_time") && n == 2) {
            stop_time = strtod(tok[1], NULL);
        } else if (!strcmp(key, "coupling") && n == 2) {
            if (!strcmp(tok[1], "jacobi")) jacobi = 1;
            else if (strcmp(tok[1], "gauss-seidel")) die("plan line %d: coupling %s: expected gauss-seidel or jacobi", line, tok[1]);
        } else if (!strcmp(key, "exchange_after_init") && n == 2) {
            exchange_after_init = atoi(tok[1]);
        } else if (!strcmp(key, "realtime") && n == 2) {
            realtime = atoi(tok[1]);
        } else if (!strcmp(key, "final_step") && n == 2) {
            final_step = strtod(tok[1], NULL);
        } else if (!strcmp(key, "inputs") && n == 2) {
            snprintf(inputs_path, sizeof inputs_path, "%s", tok[1]);
        } else if (!strcmp(key, "outputs") && n == 2) {
            snprintf(outputs_path, sizeof outputs_path, "%s", tok[1]);
        } else if (!strcmp(key, "init_outputs") && n == 2) {
            snprintf(init_outputs_path, sizeof init_outputs_path, "%s", tok[1]);
        } else {
            die("plan line %d: cannot read '%s' with %d fields", line, key, n);
        }
    }
    fclose(fp);
    if (n_fmus == 0) die("plan %s names no FMU", path);
    if (!(step_h > 0.0) || n_steps < 0) die("plan %s: expected step > 0 and steps >= 0", path);
    if (!outputs_path[0]) die("plan %s: no outputs path", path);
}

/* --- the inputs CSV: all rows in memory (a few thousand rows of a few numbers) ---------------- */
static double *table = NULL;
static long table_rows = 0;
static int table_cols = 0;

static void read_inputs(void) {
    if (!inputs_path[0]) return;
    FILE *fp = fopen(inputs_path, "r");
    if (!fp) die("cannot open inputs %s", inputs_path);
    size_t cap = 1 << 20;
    char *buf = malloc(cap);
    if (!fgets(buf, (int)cap, fp)) die("inputs %s: no header line", inputs_path);
    table_cols = 1;
    for (char *p = buf; *p; p++) table_cols += (*p == ',');
    while (fgets(buf, (int)cap, fp)) {
        if (buf[0] == '\n' || !buf[0]) continue;
        table = realloc(table, sizeof(double) * (size_t)(table_rows + 1) * (size_t)table_cols);
        char *p = buf;
        for (int c = 0; c < table_cols; c++) {
            char *end;
            table[table_rows * table_cols + c] = strtod(p, &end);
            if (end == p) die("inputs %s: row %ld column %d is not a number", inputs_path, table_rows + 1, c);
            p = (*end == ',') ? end + 1 : end;
        }
        table_rows++;
    }
    free(buf);
    fclose(fp);
    for (int k = 0; k < n_inputs; k++)
        if (inputs[k].column >= table_cols)
            die("input column %d: the inputs CSV has %d columns", inputs[k].column, table_cols);
}

/* --- exchange ---------------------------------------------------------------------------------- */
static int get_output(Slot *o) {
    Fmu *f = &fmus[o->fmu];
    fmi2Status st;
    switch (o->type) {
    case 'R': st = f->getReal(f->c, &o->vr, 1, &o->r); break;
    case 'I': st = f->getInteger(f->c, &o->vr, 1, &o->i); o->r = o->i; break;
    case 'B': st = f->getBoolean(f->c, &o->vr, 1, &o->i); o->r = o->i; break;
    default: {
        fmi2String s = NULL;
        st = f->getString(f->c, &o->vr, 1, &s);
        free(o->s);
        o->s = dup_string(st == fmi2OK ? s : "");
    }
    }
    return check(o->fmu, "fmi2Get", st);
}

static int set_value(int fmu, char type, fmi2ValueReference vr, double r, int i, const char *s) {
    Fmu *f = &fmus[fmu];
    fmi2Status st;
    switch (type) {
    case 'R': st = f->setReal(f->c, &vr, 1, &r); break;
    case 'I': st = f->setInteger(f->c, &vr, 1, &i); break;
    case 'B': st = f->setBoolean(f->c, &vr, 1, &i); break;
    default: st = f->setString(f->c, &vr, 1, &s); break;
    }
    return check(fmu, "fmi2Set", st);
}

/* Sets the inputs of FMU `fmu`: connections from `source` (the output values to take), CSV
 * columns from table row `row` (-1: none). */
static int set_inputs(int fmu, const Slot *source, long row) {
    for (int k = 0; k < n_inputs; k++) {
        Slot *in = &inputs[k];
        if (in->fmu != fmu) continue;
        if (in->source >= 0) {
            if (!source) continue;  /* Jacobi initialization: nothing is exchanged */
            const Slot *o = &source[in->source];
            if (set_value(fmu, in->type, in->vr, o->r, o->type == 'R' ? (int)o->r : o->i, o->s ? o->s : ""))
                return 1;
        } else if (row >= 0) {
            if (row >= table_rows) die("inputs %s: no row %ld", inputs_path, row + 1);
            double v = table[row * table_cols + in->column];
            if (set_value(fmu, in->type, in->vr, v, (int)v, "")) return 1;
        }
    }
    return 0;
}

static int read_outputs(int fmu) {
    for (int k = 0; k < n_outputs; k++)
        if (outputs[k].fmu == fmu && get_output(&outputs[k])) return 1;
    return 0;
}

static void write_row(FILE *out, double t) {
    fprintf(out, "%.17g", t);
    for (int k = 0; k < n_outputs; k++) {
        if (!labels[k]) continue;
        Slot *o = &outputs[k];
        if (o->type == 'R') fprintf(out, ",%.17g", o->r);
        else if (o->type == 'S') {
            fputs(",\"", out);
            for (const char *p = o->s ? o->s : ""; *p; p++) {
                if (*p == '"') fputc('"', out);
                fputc(*p == '\n' ? ' ' : *p, out);
            }
            fputc('"', out);
        } else fprintf(out, ",%d", o->i);
    }
    fputc('\n', out);
    fflush(out);
}

static void write_header(FILE *out) {
    fputs("time", out);
    for (int k = 0; k < n_outputs; k++)
        if (labels[k]) fprintf(out, ",%s", labels[k]);
    fputc('\n', out);
}

static int run(FILE *out) {
    for (int k = 0; k < n_starts; k++) {
        Slot *s = &starts[k];
        if (set_value(s->fmu, s->type, s->vr, s->r, s->i, s->s)) return 1;
    }
    for (int m = 0; m < n_fmus; m++) {
        if (check(m, "fmi2SetupExperiment", fmus[m].setupExperiment(fmus[m].c, fmi2False, 0.0, 0.0,
                                                                     stop_time > 0.0, stop_time)))
            return 1;
        if (check(m, "fmi2EnterInitializationMode", fmus[m].enterInit(fmus[m].c))) return 1;
    }
    for (int m = 0; m < n_fmus; m++)
        if (read_outputs(m)) return 1;
    if (init_outputs_path[0]) {
        FILE *init = fopen(init_outputs_path, "w");
        if (!init) die("cannot write %s", init_outputs_path);
        write_header(init);
        write_row(init, 0.0);
        fclose(init);
    }
    for (int m = 0; m < n_fmus; m++) {
        if (!jacobi && set_inputs(m, outputs, 0)) return 1;
        if (jacobi && set_inputs(m, NULL, 0)) return 1;  /* only the CSV's row 0 */
        if (check(m, "fmi2ExitInitializationMode", fmus[m].exitInit(fmus[m].c))) return 1;
        if (read_outputs(m)) return 1;
    }
    write_row(out, 0.0);
    /* Jacobi: the values every FMU steps on, copied after each step; zero before the first step
     * unless the outputs of initialization are handed over. */
    Slot *held = calloc((size_t)(n_outputs ? n_outputs : 1), sizeof(Slot));
    for (int k = 0; k < n_outputs; k++) {
        held[k] = outputs[k];
        held[k].s = NULL;
        if (!exchange_after_init) { held[k].r = 0.0; held[k].i = 0; }
    }
    const double t0 = monotonic_s();
    for (long k = 0; k < n_steps; k++) {
        double t = (double)k * step_h;
        if (realtime) sleep_until_s(t0 + t);  /* deadlines from the counter */
        for (int m = 0; m < n_fmus; m++) {
            if (jacobi) {
                if (set_inputs(m, held, k + 1)) return 1;
            } else if (set_inputs(m, outputs, k + 1)) return 1;
            if (check(m, "fmi2DoStep", fmus[m].doStep(fmus[m].c, t, step_h, fmi2True))) return 1;
            if (read_outputs(m)) return 1;
        }
        if (jacobi)
            for (int j = 0; j < n_outputs; j++) { held[j].r = outputs[j].r; held[j].i = outputs[j].i; }
        write_row(out, (double)(k + 1) * step_h);
    }
    if (final_step > 0.0) {
        double t = (double)n_steps * step_h;
        for (int m = 0; m < n_fmus; m++)
            if (check(m, "fmi2DoStep", fmus[m].doStep(fmus[m].c, t, final_step, fmi2True))) return 1;
    }
    free(held);
    return 0;
}

int main(int argc, char **argv) {
    if (argc != 2) {
        fprintf(stderr, "usage: %s PLAN\n", argv[0]);
        return HOST_ERROR;
    }
    read_plan(argv[1]);
    read_inputs();
    FILE *out = fopen(outputs_path, "w");
    if (!out) die("cannot write %s", outputs_path);
    write_header(out);
    int stopped = run(out);
    fclose(out);
    /* terminate every instance that initialized (even after a failure), then free and unload */
    for (int m = 0; m < n_fmus; m++) {
        /* after fmi2Error or fmi2Fatal only fmi2FreeInstance is allowed */
        if (!stopped || first_status <= fmi2Discard) check(m, "fmi2Terminate", fmus[m].terminate(fmus[m].c));
    }
    for (int m = 0; m < n_fmus; m++) {
        fmus[m].freeInstance(fmus[m].c);
        fprintf(stderr, "fmi2_host: %s: fmi2FreeInstance done\n", fmus[m].name);
    }
    for (int m = n_fmus - 1; m >= 0; m--) close_library(fmus[m].lib);
    fprintf(stderr, "fmi2_host: unloaded; exit status %d\n", first_status);
    fflush(stderr);
    return first_status;
}
