/*
 * TaxiAircraft -- FMI 2.0 Co-Simulation FMU of a small tail-dragger UAS
 * ("Night Vapor" class, ~25 g) taxiing on a flat floor.
 *
 * Written for SAFE-TAXI.  The FMI 2.0 standard headers (fmi2Functions.h and
 * friends) are NOT part of this directory: sim_models/build.py takes them from
 * the installed fmpy package at build time.
 *
 * ---------------------------------------------------------------------------
 * Frame and units
 * ---------------------------------------------------------------------------
 *   ENU ground frame: x = East, y = North; metres, radians, seconds, newtons.
 *   (px, py)  position of the reference point = mid-point of the main gear
 *             axle (the non-steered axle of the bicycle model).
 *   theta     heading, measured from +x (East), counter-clockwise positive,
 *             wrapped to (-pi, pi].
 *   v         forward (along-heading) ground speed, v >= 0 (no reverse).
 *
 * ---------------------------------------------------------------------------
 * Inputs (as the PPM converter drives the receiver)
 * ---------------------------------------------------------------------------
 *   ppm_throttle_us  pulse width, 1000..2000 us -> throttle command
 *                    u_t = (us - 1000) / 1000 in [0, 1]      (clamped)
 *   ppm_rudder_us    pulse width, 1000..2000 us -> rudder command
 *                    delta_c = (us - 1500) / 500 * rudder_max (clamped)
 *                    > 1500 us = yaw left = positive delta = CCW turn.
 *   wind_x, wind_y   air velocity over ground (m/s, ENU).  Treated as constant
 *                    over a communication step; the harness may change it
 *                    between steps (gusts).
 *   Out-of-range pulse widths are clamped (the ESC and servo saturate).
 *
 * ---------------------------------------------------------------------------
 * Dynamics
 * ---------------------------------------------------------------------------
 *   Actuator lags (first order):
 *     throttle_f' = (u_t     - throttle_f) / tau_motor
 *     delta'      = (delta_c - delta)      / tau_rudder
 *   (tau <= 0 means no lag.)  Inputs are held over a communication step, so
 *   these are integrated with their exact exponential solution.
 *
 *   Longitudinal (m = mass, W = m g):
 *     T       = k_thrust * throttle_f
 *     rolling:  m v' = T - mu_roll W - c_drag v - c_drag_quad v^2
 *     stopped:  v = 0 and stays 0 while T <= mu_static W   (breakaway)
 *   The aircraft breaks away when T > mu_static W at the start of an internal
 *   sub-step; it stops (v clamped to 0, regime "stopped") when v reaches 0.
 *   c_drag lumps the speed-dependent losses (prop thrust fall-off with
 *   airspeed, wheel bearings, airframe drag); real aerodynamic drag of the
 *   airframe at 0.5 m/s is negligible.  Drag acts on ground speed.
 *
 *   Kinematic bicycle (wheelbase L) plus a simple crosswind model:
 *     w_perp = -wind_x sin(theta) + wind_y cos(theta)   (wind component to the
 *              aircraft's left, i.e. along the left normal n = (-sin, cos))
 *     v_lat  = k_drift * w_perp                          (side slip, m/s)
 *     px'    = v cos(theta) - v_lat sin(theta)
 *     py'    = v sin(theta) + v_lat cos(theta)
 *     theta' = v / L * tan(delta) - k_weathercock * w_perp
 *   The weathercock term turns the nose INTO the wind (wind from the right,
 *   w_perp > 0, yaws the nose right = clockwise).  Both wind terms act only
 *   while rolling; at rest the static tyre friction holds the aircraft
 *   (assumption valid for the modest winds of an indoor taxi test).
 *   With zero wind the model is exactly the kinematic bicycle model.
 *
 *   Integration: each fmi2DoStep of size H is split into n = ceil(H / h)
 *   equal sub-steps (h = h_internal, default 1 ms).  Per sub-step the friction
 *   regime is fixed at its start, the lags are evaluated analytically, and
 *   (v, px, py, theta) are advanced with classical RK4.
 *
 * ---------------------------------------------------------------------------
 * Variables: see modelDescription.xml; the value references are the VR_*
 * constants below and build.py checks that both agree.
 */

#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"

#define MODEL_IDENTIFIER "TaxiAircraft"
#define MODEL_GUID "{8c4f0a52-3b1d-4e7a-9a6e-5f2c1d7b9e31}"

#ifndef M_PI
#define M_PI 3.14159265358979323846
#endif

/* ---- value references -------------------------------------------------- */
enum {
    /* inputs */
    VR_PPM_THROTTLE_US = 0,
    VR_PPM_RUDDER_US = 1,
    VR_WIND_X = 2,
    VR_WIND_Y = 3,
    /* outputs */
    VR_PX = 10,
    VR_PY = 11,
    VR_THETA = 12,
    VR_V = 13,
    VR_THROTTLE_FILTERED = 14,
    VR_RUDDER_ANGLE = 15,
    /* parameters */
    VR_MASS = 100,
    VR_G = 101,
    VR_WHEELBASE = 102,
    VR_TAU_MOTOR = 103,
    VR_TAU_RUDDER = 104,
    VR_K_THRUST = 105,
    VR_MU_ROLL = 106,
    VR_MU_STATIC = 107,
    VR_C_DRAG = 108,
    VR_C_DRAG_QUAD = 109,
    VR_RUDDER_MAX = 110,
    VR_K_DRIFT = 111,
    VR_K_WEATHERCOCK = 112,
    VR_PX0 = 113,
    VR_PY0 = 114,
    VR_THETA0 = 115,
    VR_V0 = 116,
    VR_THROTTLE_FILTERED0 = 117,
    VR_RUDDER_ANGLE0 = 118,
    VR_H_INTERNAL = 119,
    VR_COUNT = 120
};

enum Kind { K_NONE = 0, K_INPUT, K_OUTPUT, K_PARAM_FIXED, K_PARAM_TUNABLE };

static enum Kind vr_kind(fmi2ValueReference vr)
{
    if (vr <= VR_WIND_Y) return K_INPUT;
    if (vr >= VR_PX && vr <= VR_RUDDER_ANGLE) return K_OUTPUT;
    switch (vr) {
    case VR_TAU_MOTOR: case VR_TAU_RUDDER: case VR_K_THRUST: case VR_MU_ROLL:
    case VR_MU_STATIC: case VR_C_DRAG: case VR_C_DRAG_QUAD: case VR_K_DRIFT:
    case VR_K_WEATHERCOCK:
        return K_PARAM_TUNABLE;
    case VR_MASS: case VR_G: case VR_WHEELBASE: case VR_RUDDER_MAX:
    case VR_PX0: case VR_PY0: case VR_THETA0: case VR_V0:
    case VR_THROTTLE_FILTERED0: case VR_RUDDER_ANGLE0: case VR_H_INTERNAL:
        return K_PARAM_FIXED;
    default:
        return K_NONE;
    }
}

/* ---- instance ------------------------------------------------------------ */
typedef enum {
    MODE_INSTANTIATED = 0,
    MODE_INIT,
    MODE_STEP,
    MODE_TERMINATED,
    MODE_ERROR
} Mode;

/* Everything that makes up the simulation state (copied for FMU states). */
typedef struct {
    double r[VR_COUNT];   /* all Real variables, indexed by value reference */
    double time;
    int rolling;          /* 1: rolling friction regime, 0: at rest */
    int mode;
} SimState;

typedef struct {
    SimState s;
    char *instanceName;
    fmi2CallbackFunctions cb;
    int loggingOn;
} Instance;

static void set_defaults(SimState *s)
{
    memset(s, 0, sizeof(*s));
    s->r[VR_PPM_THROTTLE_US] = 1000.0;
    s->r[VR_PPM_RUDDER_US] = 1500.0;
    s->r[VR_WIND_X] = 0.0;
    s->r[VR_WIND_Y] = 0.0;

    s->r[VR_MASS] = 0.025;
    s->r[VR_G] = 9.81;
    s->r[VR_WHEELBASE] = 0.5;
    s->r[VR_TAU_MOTOR] = 0.031;
    s->r[VR_TAU_RUDDER] = 0.056;
    s->r[VR_K_THRUST] = 0.14;
    s->r[VR_MU_ROLL] = 0.03;
    s->r[VR_MU_STATIC] = 0.05;
    s->r[VR_C_DRAG] = 0.04;
    s->r[VR_C_DRAG_QUAD] = 0.0;
    s->r[VR_RUDDER_MAX] = M_PI / 6.0;
    s->r[VR_K_DRIFT] = 0.05;
    s->r[VR_K_WEATHERCOCK] = 0.1;
    s->r[VR_PX0] = 0.0;
    s->r[VR_PY0] = 0.0;
    s->r[VR_THETA0] = 0.0;
    s->r[VR_V0] = 0.0;
    s->r[VR_THROTTLE_FILTERED0] = 0.0;
    s->r[VR_RUDDER_ANGLE0] = 0.0;
    s->r[VR_H_INTERNAL] = 0.001;
}

static double wrap_angle(double a)
{
    /* to (-pi, pi] */
    a = fmod(a + M_PI, 2.0 * M_PI);
    if (a < 0.0) a += 2.0 * M_PI;
    a -= M_PI;
    if (a <= -M_PI) a += 2.0 * M_PI;
    return a;
}

/* Copy the start-state parameters into the states. */
static void init_states(SimState *s)
{
    s->r[VR_PX] = s->r[VR_PX0];
    s->r[VR_PY] = s->r[VR_PY0];
    s->r[VR_THETA] = wrap_angle(s->r[VR_THETA0]);
    s->r[VR_V] = s->r[VR_V0] > 0.0 ? s->r[VR_V0] : 0.0;
    s->r[VR_THROTTLE_FILTERED] = s->r[VR_THROTTLE_FILTERED0];
    s->r[VR_RUDDER_ANGLE] = s->r[VR_RUDDER_ANGLE0];
    s->rolling = s->r[VR_V] > 0.0;
}

/* ---- logging ------------------------------------------------------------- */
static void logmsg(Instance *inst, fmi2Status status, const char *category,
                   const char *fmt, ...)
{
    char buf[512];
    va_list ap;
    if (!inst || !inst->cb.logger) return;
    if (status == fmi2OK && !inst->loggingOn) return;
    va_start(ap, fmt);
    vsnprintf(buf, sizeof(buf), fmt, ap);
    va_end(ap);
    inst->cb.logger(inst->cb.componentEnvironment, inst->instanceName, status,
                    category, "%s", buf);
}

#define LOG_ERROR(inst, ...) logmsg((inst), fmi2Error, "logStatusError", __VA_ARGS__)

static int check_mode(Instance *inst, const char *fn, unsigned allowed_mask)
{
    if (!inst) return 0;
    if (!((1u << inst->s.mode) & allowed_mask)) {
        LOG_ERROR(inst, "%s: not allowed in mode %d", fn, inst->s.mode);
        return 0;
    }
    return 1;
}

#define M_INSTANTIATED (1u << MODE_INSTANTIATED)
#define M_INIT (1u << MODE_INIT)
#define M_STEP (1u << MODE_STEP)
#define M_TERMINATED (1u << MODE_TERMINATED)
#define M_ERROR (1u << MODE_ERROR)
#define M_ANY (M_INSTANTIATED | M_INIT | M_STEP | M_TERMINATED | M_ERROR)

/* Parameter sanity; returns NULL or a description of the problem. */
static const char *check_params(const SimState *s)
{
    const double *r = s->r;
    if (!(r[VR_MASS] > 0.0)) return "mass must be > 0";
    if (!(r[VR_G] > 0.0)) return "g must be > 0";
    if (!(r[VR_WHEELBASE] > 0.0)) return "wheelbase must be > 0";
    if (!(r[VR_TAU_MOTOR] >= 0.0)) return "tau_motor must be >= 0";
    if (!(r[VR_TAU_RUDDER] >= 0.0)) return "tau_rudder must be >= 0";
    if (!(r[VR_K_THRUST] >= 0.0)) return "k_thrust must be >= 0";
    if (!(r[VR_MU_ROLL] >= 0.0)) return "mu_roll must be >= 0";
    if (!(r[VR_MU_STATIC] >= 0.0)) return "mu_static must be >= 0";
    if (!(r[VR_C_DRAG] >= 0.0)) return "c_drag must be >= 0";
    if (!(r[VR_C_DRAG_QUAD] >= 0.0)) return "c_drag_quad must be >= 0";
    if (!(r[VR_RUDDER_MAX] >= 0.0 && r[VR_RUDDER_MAX] < 0.5 * M_PI))
        return "rudder_max must be in [0, pi/2)";
    if (!(r[VR_H_INTERNAL] > 0.0 && r[VR_H_INTERNAL] <= 0.1))
        return "h_internal must be in (0, 0.1]";
    if (!(fabs(r[VR_RUDDER_ANGLE0]) < 0.5 * M_PI))
        return "rudder_angle0 must be in (-pi/2, pi/2)";
    return NULL;
}

/* ---- physics ------------------------------------------------------------- */
static double clamp(double x, double lo, double hi)
{
    return x < lo ? lo : (x > hi ? hi : x);
}

/* First-order lag evaluated analytically s seconds after x0, input u held. */
static double lag_at(double x0, double u, double tau, double s)
{
    if (tau <= 0.0) return u;
    return u + (x0 - u) * exp(-s / tau);
}

typedef struct {
    double v, px, py, theta;
} Kin;

typedef struct {
    double m, W, L, kT, mu_r, c1, c2, kd, kw, wx, wy;
} Consts;

static void deriv(const Consts *c, int rolling, double thr, double delta,
                  const Kin *x, Kin *dx)
{
    double v, st, ct, wperp, vlat;
    if (!rolling) {
        dx->v = dx->px = dx->py = dx->theta = 0.0;
        return;
    }
    v = x->v > 0.0 ? x->v : 0.0;
    st = sin(x->theta);
    ct = cos(x->theta);
    wperp = -c->wx * st + c->wy * ct;
    vlat = c->kd * wperp;
    dx->v = (c->kT * thr - c->mu_r * c->W - c->c1 * v - c->c2 * v * v) / c->m;
    dx->px = v * ct - vlat * st;
    dx->py = v * st + vlat * ct;
    dx->theta = v / c->L * tan(delta) - c->kw * wperp;
}

static void advance(SimState *s, double H)
{
    double *r = s->r;
    double h_nom = r[VR_H_INTERNAL];
    long n, i;
    double h, u_t, d_c, tau_m, tau_r, F_static;
    Consts c;

    if (H <= 0.0) return;
    n = (long)ceil(H / h_nom - 1e-9);
    if (n < 1) n = 1;
    h = H / (double)n;

    u_t = clamp((r[VR_PPM_THROTTLE_US] - 1000.0) / 1000.0, 0.0, 1.0);
    d_c = clamp((r[VR_PPM_RUDDER_US] - 1500.0) / 500.0, -1.0, 1.0) * r[VR_RUDDER_MAX];
    tau_m = r[VR_TAU_MOTOR];
    tau_r = r[VR_TAU_RUDDER];

    c.m = r[VR_MASS];
    c.W = r[VR_MASS] * r[VR_G];
    c.L = r[VR_WHEELBASE];
    c.kT = r[VR_K_THRUST];
    c.mu_r = r[VR_MU_ROLL];
    c.c1 = r[VR_C_DRAG];
    c.c2 = r[VR_C_DRAG_QUAD];
    c.kd = r[VR_K_DRIFT];
    c.kw = r[VR_K_WEATHERCOCK];
    c.wx = r[VR_WIND_X];
    c.wy = r[VR_WIND_Y];
    F_static = r[VR_MU_STATIC] * c.W;

    for (i = 0; i < n; ++i) {
        double thr0 = r[VR_THROTTLE_FILTERED];
        double del0 = r[VR_RUDDER_ANGLE];
        double thr_h2 = lag_at(thr0, u_t, tau_m, 0.5 * h);
        double del_h2 = lag_at(del0, d_c, tau_r, 0.5 * h);
        double thr_h = lag_at(thr0, u_t, tau_m, h);
        double del_h = lag_at(del0, d_c, tau_r, h);
        Kin x, k1, k2, k3, k4, xt;

        /* friction regime for this sub-step */
        if (!s->rolling) {
            if (c.kT * thr0 > F_static) s->rolling = 1;
        }

        x.v = r[VR_V];
        x.px = r[VR_PX];
        x.py = r[VR_PY];
        x.theta = r[VR_THETA];

        if (s->rolling) {
            deriv(&c, 1, thr0, del0, &x, &k1);
            xt.v = x.v + 0.5 * h * k1.v;
            xt.px = x.px + 0.5 * h * k1.px;
            xt.py = x.py + 0.5 * h * k1.py;
            xt.theta = x.theta + 0.5 * h * k1.theta;
            deriv(&c, 1, thr_h2, del_h2, &xt, &k2);
            xt.v = x.v + 0.5 * h * k2.v;
            xt.px = x.px + 0.5 * h * k2.px;
            xt.py = x.py + 0.5 * h * k2.py;
            xt.theta = x.theta + 0.5 * h * k2.theta;
            deriv(&c, 1, thr_h2, del_h2, &xt, &k3);
            xt.v = x.v + h * k3.v;
            xt.px = x.px + h * k3.px;
            xt.py = x.py + h * k3.py;
            xt.theta = x.theta + h * k3.theta;
            deriv(&c, 1, thr_h, del_h, &xt, &k4);

            x.v += h / 6.0 * (k1.v + 2.0 * k2.v + 2.0 * k3.v + k4.v);
            x.px += h / 6.0 * (k1.px + 2.0 * k2.px + 2.0 * k3.px + k4.px);
            x.py += h / 6.0 * (k1.py + 2.0 * k2.py + 2.0 * k3.py + k4.py);
            x.theta += h / 6.0 * (k1.theta + 2.0 * k2.theta + 2.0 * k3.theta + k4.theta);

            if (x.v <= 0.0) {
                /* came to rest within this sub-step: static friction holds */
                x.v = 0.0;
                s->rolling = 0;
            }
        }

        r[VR_V] = x.v;
        r[VR_PX] = x.px;
        r[VR_PY] = x.py;
        r[VR_THETA] = wrap_angle(x.theta);
        r[VR_THROTTLE_FILTERED] = thr_h;
        r[VR_RUDDER_ANGLE] = del_h;
    }
    s->time += H;
}

/* ---- FMI 2.0 API: common functions -------------------------------------- */
const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn,
                               size_t nCategories, const fmi2String categories[])
{
    Instance *inst = (Instance *)c;
    (void)nCategories;
    (void)categories;
    if (!inst) return fmi2Error;
    inst->loggingOn = loggingOn ? 1 : 0;
    return fmi2OK;
}

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType,
                              fmi2String fmuGUID, fmi2String fmuResourceLocation,
                              const fmi2CallbackFunctions *functions,
                              fmi2Boolean visible, fmi2Boolean loggingOn)
{
    Instance *inst;
    size_t len;
    (void)fmuResourceLocation;
    (void)visible;

    if (!functions) return NULL;
    if (!instanceName || !instanceName[0]) instanceName = MODEL_IDENTIFIER;

    if (fmuType != fmi2CoSimulation || !fmuGUID || strcmp(fmuGUID, MODEL_GUID) != 0) {
        if (functions->logger)
            functions->logger(functions->componentEnvironment, instanceName, fmi2Error,
                              "logStatusError",
                              fmuType != fmi2CoSimulation
                                  ? "only fmi2CoSimulation is supported"
                                  : "GUID mismatch (expected " MODEL_GUID ")");
        return NULL;
    }

    if (functions->allocateMemory)
        inst = (Instance *)functions->allocateMemory(1, sizeof(Instance));
    else
        inst = (Instance *)calloc(1, sizeof(Instance));
    if (!inst) return NULL;
    memset(inst, 0, sizeof(*inst));
    inst->cb = *functions;

    len = strlen(instanceName) + 1;
    inst->instanceName = (char *)(functions->allocateMemory
                                      ? functions->allocateMemory(len, 1)
                                      : calloc(len, 1));
    if (!inst->instanceName) {
        if (functions->freeMemory) functions->freeMemory(inst); else free(inst);
        return NULL;
    }
    memcpy(inst->instanceName, instanceName, len);
    inst->loggingOn = loggingOn ? 1 : 0;

    set_defaults(&inst->s);
    init_states(&inst->s);
    inst->s.mode = MODE_INSTANTIATED;
    logmsg(inst, fmi2OK, "logAll", "instantiated");
    return (fmi2Component)inst;
}

static void free_mem(Instance *inst, void *p)
{
    if (!p) return;
    if (inst->cb.freeMemory) inst->cb.freeMemory(p); else free(p);
}

void fmi2FreeInstance(fmi2Component c)
{
    Instance *inst = (Instance *)c;
    if (!inst) return;
    free_mem(inst, inst->instanceName);
    free_mem(inst, inst);
}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined,
                               fmi2Real tolerance, fmi2Real startTime,
                               fmi2Boolean stopTimeDefined, fmi2Real stopTime)
{
    Instance *inst = (Instance *)c;
    (void)toleranceDefined;
    (void)tolerance;
    (void)stopTimeDefined;
    (void)stopTime;
    if (!check_mode(inst, "fmi2SetupExperiment", M_INSTANTIATED)) return fmi2Error;
    inst->s.time = startTime;
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c)
{
    Instance *inst = (Instance *)c;
    if (!check_mode(inst, "fmi2EnterInitializationMode", M_INSTANTIATED)) return fmi2Error;
    inst->s.mode = MODE_INIT;
    init_states(&inst->s);
    return fmi2OK;
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c)
{
    Instance *inst = (Instance *)c;
    const char *problem;
    if (!check_mode(inst, "fmi2ExitInitializationMode", M_INIT)) return fmi2Error;
    problem = check_params(&inst->s);
    if (problem) {
        LOG_ERROR(inst, "invalid parameters: %s", problem);
        inst->s.mode = MODE_ERROR;
        return fmi2Error;
    }
    init_states(&inst->s);
    inst->s.mode = MODE_STEP;
    return fmi2OK;
}

fmi2Status fmi2Terminate(fmi2Component c)
{
    Instance *inst = (Instance *)c;
    if (!check_mode(inst, "fmi2Terminate", M_STEP)) return fmi2Error;
    inst->s.mode = MODE_TERMINATED;
    return fmi2OK;
}

fmi2Status fmi2Reset(fmi2Component c)
{
    Instance *inst = (Instance *)c;
    if (!check_mode(inst, "fmi2Reset", M_ANY)) return fmi2Error;
    set_defaults(&inst->s);
    init_states(&inst->s);
    inst->s.mode = MODE_INSTANTIATED;
    return fmi2OK;
}

/* ---- get / set ----------------------------------------------------------- */
fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                       fmi2Real value[])
{
    Instance *inst = (Instance *)c;
    size_t i;
    if (!check_mode(inst, "fmi2GetReal", M_INIT | M_STEP | M_TERMINATED | M_ERROR | M_INSTANTIATED))
        return fmi2Error;
    if (nvr > 0 && (!vr || !value)) return fmi2Error;
    if (inst->s.mode == MODE_INIT) init_states(&inst->s);
    for (i = 0; i < nvr; ++i) {
        if (vr[i] >= VR_COUNT || vr_kind(vr[i]) == K_NONE) {
            LOG_ERROR(inst, "fmi2GetReal: unknown value reference %u", vr[i]);
            return fmi2Error;
        }
        value[i] = inst->s.r[vr[i]];
    }
    return fmi2OK;
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                       const fmi2Real value[])
{
    Instance *inst = (Instance *)c;
    size_t i;
    if (!check_mode(inst, "fmi2SetReal", M_INSTANTIATED | M_INIT | M_STEP)) return fmi2Error;
    if (nvr > 0 && (!vr || !value)) return fmi2Error;
    /* check everything first so that a failing call changes nothing */
    for (i = 0; i < nvr; ++i) {
        enum Kind k = vr[i] < VR_COUNT ? vr_kind(vr[i]) : K_NONE;
        if (k == K_NONE) {
            LOG_ERROR(inst, "fmi2SetReal: unknown value reference %u", vr[i]);
            return fmi2Error;
        }
        if (k == K_OUTPUT) {
            LOG_ERROR(inst, "fmi2SetReal: value reference %u is an output", vr[i]);
            return fmi2Error;
        }
        if (k == K_PARAM_FIXED && inst->s.mode == MODE_STEP) {
            LOG_ERROR(inst, "fmi2SetReal: fixed parameter %u cannot be changed after initialization", vr[i]);
            return fmi2Error;
        }
        if (!isfinite(value[i])) {
            LOG_ERROR(inst, "fmi2SetReal: value for %u is not finite", vr[i]);
            return fmi2Error;
        }
    }
    for (i = 0; i < nvr; ++i) inst->s.r[vr[i]] = value[i];
    if (inst->s.mode == MODE_STEP) {
        const char *problem = check_params(&inst->s);
        if (problem) {
            LOG_ERROR(inst, "invalid parameters: %s", problem);
            inst->s.mode = MODE_ERROR;
            return fmi2Error;
        }
    } else {
        init_states(&inst->s);
    }
    return fmi2OK;
}

static fmi2Status no_such_variable(fmi2Component c, const char *fn, size_t nvr)
{
    Instance *inst = (Instance *)c;
    if (!inst) return fmi2Error;
    if (nvr == 0) return fmi2OK;
    LOG_ERROR(inst, "%s: this FMU has no variables of that type", fn);
    return fmi2Error;
}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Integer value[])
{ (void)vr; (void)value; return no_such_variable(c, "fmi2GetInteger", nvr); }
fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Boolean value[])
{ (void)vr; (void)value; return no_such_variable(c, "fmi2GetBoolean", nvr); }
fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2String value[])
{ (void)vr; (void)value; return no_such_variable(c, "fmi2GetString", nvr); }
fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Integer value[])
{ (void)vr; (void)value; return no_such_variable(c, "fmi2SetInteger", nvr); }
fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Boolean value[])
{ (void)vr; (void)value; return no_such_variable(c, "fmi2SetBoolean", nvr); }
fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2String value[])
{ (void)vr; (void)value; return no_such_variable(c, "fmi2SetString", nvr); }

/* ---- FMU state ----------------------------------------------------------- */
fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *FMUstate)
{
    Instance *inst = (Instance *)c;
    SimState *st;
    if (!check_mode(inst, "fmi2GetFMUstate", M_ANY) || !FMUstate) return fmi2Error;
    st = (SimState *)*FMUstate;
    if (!st) {
        st = (SimState *)(inst->cb.allocateMemory ? inst->cb.allocateMemory(1, sizeof(SimState))
                                                  : calloc(1, sizeof(SimState)));
        if (!st) return fmi2Error;
    }
    *st = inst->s;
    *FMUstate = (fmi2FMUstate)st;
    return fmi2OK;
}

fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate FMUstate)
{
    Instance *inst = (Instance *)c;
    if (!check_mode(inst, "fmi2SetFMUstate", M_ANY) || !FMUstate) return fmi2Error;
    inst->s = *(SimState *)FMUstate;
    return fmi2OK;
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *FMUstate)
{
    Instance *inst = (Instance *)c;
    if (!inst || !FMUstate) return fmi2Error;
    free_mem(inst, *FMUstate);
    *FMUstate = NULL;
    return fmi2OK;
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate FMUstate, size_t *size)
{
    (void)FMUstate;
    if (!c || !size) return fmi2Error;
    *size = sizeof(SimState);
    return fmi2OK;
}

fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate FMUstate,
                                 fmi2Byte serializedState[], size_t size)
{
    if (!c || !FMUstate || !serializedState || size < sizeof(SimState)) return fmi2Error;
    memcpy(serializedState, FMUstate, sizeof(SimState));
    return fmi2OK;
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte serializedState[],
                                   size_t size, fmi2FMUstate *FMUstate)
{
    Instance *inst = (Instance *)c;
    SimState *st;
    if (!inst || !serializedState || !FMUstate || size != sizeof(SimState)) return fmi2Error;
    st = (SimState *)*FMUstate;
    if (!st) {
        st = (SimState *)(inst->cb.allocateMemory ? inst->cb.allocateMemory(1, sizeof(SimState))
                                                  : calloc(1, sizeof(SimState)));
        if (!st) return fmi2Error;
    }
    memcpy(st, serializedState, sizeof(SimState));
    *FMUstate = (fmi2FMUstate)st;
    return fmi2OK;
}

fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference vUnknown_ref[],
                                        size_t nUnknown, const fmi2ValueReference vKnown_ref[],
                                        size_t nKnown, const fmi2Real dvKnown[], fmi2Real dvUnknown[])
{
    (void)vUnknown_ref; (void)nUnknown; (void)vKnown_ref; (void)nKnown; (void)dvKnown; (void)dvUnknown;
    LOG_ERROR((Instance *)c, "fmi2GetDirectionalDerivative is not provided");
    return fmi2Error;
}

/* ---- Co-Simulation ------------------------------------------------------- */
fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                       const fmi2Integer order[], const fmi2Real value[])
{
    (void)vr; (void)order; (void)value;
    if (!c) return fmi2Error;
    if (nvr == 0) return fmi2OK;
    LOG_ERROR((Instance *)c, "fmi2SetRealInputDerivatives: not supported (canInterpolateInputs=false)");
    return fmi2Error;
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                        const fmi2Integer order[], fmi2Real value[])
{
    (void)vr; (void)order; (void)value;
    if (!c) return fmi2Error;
    if (nvr == 0) return fmi2OK;
    LOG_ERROR((Instance *)c, "fmi2GetRealOutputDerivatives: not supported (maxOutputDerivativeOrder=0)");
    return fmi2Error;
}

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint,
                      fmi2Real communicationStepSize,
                      fmi2Boolean noSetFMUStatePriorToCurrentPoint)
{
    Instance *inst = (Instance *)c;
    (void)noSetFMUStatePriorToCurrentPoint;
    if (!check_mode(inst, "fmi2DoStep", M_STEP)) return fmi2Error;
    if (!(communicationStepSize >= 0.0) || !isfinite(communicationStepSize)) {
        LOG_ERROR(inst, "fmi2DoStep: invalid step size %g", communicationStepSize);
        return fmi2Error;
    }
    if (fabs(currentCommunicationPoint - inst->s.time) > 1e-9 * (1.0 + fabs(inst->s.time))) {
        /* the master's clock is authoritative; follow it */
        logmsg(inst, fmi2OK, "logAll", "fmi2DoStep: time %.9g differs from internal %.9g",
               currentCommunicationPoint, inst->s.time);
        inst->s.time = currentCommunicationPoint;
    }
    advance(&inst->s, communicationStepSize);
    inst->s.time = currentCommunicationPoint + communicationStepSize;
    return fmi2OK;
}

fmi2Status fmi2CancelStep(fmi2Component c)
{
    Instance *inst = (Instance *)c;
    if (!inst) return fmi2Error;
    LOG_ERROR(inst, "fmi2CancelStep: fmi2DoStep always completes synchronously");
    return fmi2Error;
}

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *value)
{
    (void)s;
    if (!c || !value) return fmi2Error;
    *value = fmi2OK;   /* steps never run asynchronously */
    return fmi2OK;
}

fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value)
{
    Instance *inst = (Instance *)c;
    if (!inst || !value) return fmi2Error;
    if (s == fmi2LastSuccessfulTime) {
        *value = inst->s.time;
        return fmi2OK;
    }
    return fmi2Discard;
}

fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *value)
{
    (void)s; (void)value;
    return c ? fmi2Discard : fmi2Error;
}

fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *value)
{
    if (!c || !value) return fmi2Error;
    if (s == fmi2Terminated) {
        *value = fmi2False;
        return fmi2OK;
    }
    return fmi2Discard;
}

fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *value)
{
    (void)s; (void)value;
    return c ? fmi2Discard : fmi2Error;
}
