/* calib_generic.c - virtual static markers of a generic adult.
 *
 * The shipped model (configs/models/pig_fullbody.json) is the calibration of
 * these markers, so it obeys exactly the rules a real subject does. Positions
 * are fractions of the body height H (segment proportions after Drillis and
 * Contini as tabulated by Winter, "Biomechanics and Motor Control of Human
 * Movement"), the measurements use the same fractions of leg length as the
 * estimates in calib.c, and the placement follows the Plug-in Gait marker
 * guide (wands in the frontal plane of their segment, joint markers lateral
 * of the joint centre by width/2 + marker radius). World: feet on z = 0,
 * facing +x, left = +y.
 */
#include "solver/calib.h"

#include <math.h>
#include <stdio.h>
#include <string.h>

#include "solver/vecmath.h"

typedef struct gen {
    calib_point *pts;
    size_t n, cap;
} gen;

static void put(gen *g, const char *name, const double p[3])
{
    if (g->n < g->cap) {
        snprintf(g->pts[g->n].name, sizeof g->pts[g->n].name, "%s", name);
        vm_copy(g->pts[g->n].p, p);
    }
    g->n++;
}

static void put_side(gen *g, char side, const char *name, const double p[3])
{
    char n[16];
    snprintf(n, sizeof n, "%c%s", side, name);
    put(g, n, p);
}

static void meas(calib_meas *m, double v)
{
    m->value = v;
    snprintf(m->source, sizeof m->source, "generic adult proportions");
}

int calib_generic_markers(double height, double marker_diameter, calib_point *pts, size_t cap,
                          calib_meas mm[CALIB_NMEAS])
{
    const double H = height, r = marker_diameter / 2;
    if (!(H > 0) || !(r > 0) || !pts || !mm)
        return SOLVER_EINVAL;
    gen g = {pts, 0, cap};

    /* Measurements. */
    for (int i = 0; i < CALIB_NMEAS; i++) {
        mm[i].value = NAN;
        mm[i].source[0] = 0;
    }
    const double leg = 0.53 * H;
    meas(&mm[CALIB_HEIGHT], H);
    meas(&mm[CALIB_BODYMASS], 70.0);
    meas(&mm[CALIB_INTER_ASIS], 0.14 * H);
    for (int s = 0; s < 2; s++) {
        meas(&mm[s ? CALIB_R_LEG : CALIB_L_LEG], leg);
        meas(&mm[s ? CALIB_R_ASIS_TROC : CALIB_L_ASIS_TROC], calib_asis_troc_estimate(leg));
        meas(&mm[s ? CALIB_R_KNEE_WIDTH : CALIB_L_KNEE_WIDTH], 0.115 * leg);
        meas(&mm[s ? CALIB_R_ANKLE_WIDTH : CALIB_L_ANKLE_WIDTH], 0.075 * leg);
        meas(&mm[s ? CALIB_R_SHOULDER_OFFSET : CALIB_L_SHOULDER_OFFSET], 0.05 * leg);
        meas(&mm[s ? CALIB_R_ELBOW_WIDTH : CALIB_L_ELBOW_WIDTH], 0.085 * leg);
        meas(&mm[s ? CALIB_R_WRIST_WIDTH : CALIB_L_WRIST_WIDTH], 0.06 * leg);
        meas(&mm[s ? CALIB_R_HAND_THICKNESS : CALIB_L_HAND_THICKNESS], 0.033 * leg);
    }
    const double iad = mm[CALIB_INTER_ASIS].value;

    /* Pelvis: ASIS level, PSIS behind and higher (about 10 degrees of
     * anterior tilt), SACR just behind their midpoint. */
    const double za = 0.565 * H;
    double lasi[3] = {0, iad / 2, za}, rasi[3] = {0, -iad / 2, za};
    double lpsi[3] = {-0.09 * H, 0.025 * H, za + 0.017 * H};
    double rpsi[3] = {-0.09 * H, -0.025 * H, za + 0.017 * H};
    double sacr[3];
    vm_mid(sacr, lpsi, rpsi);
    sacr[0] -= 0.005 * H;
    put(&g, "LASI", lasi);
    put(&g, "RASI", rasi);
    put(&g, "LPSI", lpsi);
    put(&g, "RPSI", rpsi);
    put(&g, "SACR", sacr);

    /* Hip centres by the regression (same frame as calib_static). */
    double px[3], py[3], pz[3], o[3], mpsi[3], t[3];
    vm_mid(o, lasi, rasi);
    vm_mid(mpsi, lpsi, rpsi);
    vm_sub(py, lasi, rasi);
    vm_normalize(py);
    vm_sub(t, o, mpsi);
    vm_axpy(px, t, -vm_dot(t, py), py);
    vm_normalize(px);
    vm_cross(pz, px, py);
    double hjc[2][3];
    for (int s = 0; s < 2; s++) {
        double h[3];
        calib_hip_regression(leg, calib_asis_troc_estimate(leg), iad, r, s ? -1 : 1, h);
        vm_copy(hjc[s], o);
        vm_axpy(hjc[s], hjc[s], h[0], px);
        vm_axpy(hjc[s], hjc[s], h[1], py);
        vm_axpy(hjc[s], hjc[s], h[2], pz);
    }
    const double hx = 0.5 * (hjc[0][0] + hjc[1][0]); /* the body's vertical line */

    /* Legs: straight and vertical under the hips, feet forward. */
    for (int s = 0; s < 2; s++) {
        const char side = s ? 'R' : 'L';
        const double lat = s ? -1.0 : 1.0; /* lateral = lat * y */
        double kjc[3] = {hjc[s][0], hjc[s][1], 0.285 * H};
        double ajc[3] = {hjc[s][0], hjc[s][1], 0.045 * H};
        double p[3];
        vm_copy(p, kjc);
        p[1] += lat * (mm[CALIB_L_KNEE_WIDTH].value / 2 + r);
        put_side(&g, side, "KNE", p);
        vm_copy(p, hjc[s]);
        vm_axpy(p, p, 0.6, (double[3]){0, 0, kjc[2] - hjc[s][2]});
        p[1] += lat * 0.05 * H;
        put_side(&g, side, "THI", p);
        vm_copy(p, ajc);
        p[1] += lat * (mm[CALIB_L_ANKLE_WIDTH].value / 2 + r);
        put_side(&g, side, "ANK", p);
        vm_copy(p, kjc);
        p[2] += 0.65 * (ajc[2] - kjc[2]);
        p[1] += lat * 0.04 * H;
        put_side(&g, side, "TIB", p);
        vm_set(p, ajc[0] - 0.035 * H, ajc[1], 0.02 * H);
        put_side(&g, side, "HEE", p);
        vm_set(p, ajc[0] + 0.085 * H, ajc[1], 0.017 * H);
        put_side(&g, side, "TOE", p);
    }

    /* Trunk markers in the sagittal plane, the back marker on the right. */
    double clav[3] = {hx + 0.055 * H, 0, 0.818 * H}, c7[3] = {hx - 0.055 * H, 0, 0.838 * H};
    double strn[3] = {hx + 0.07 * H, 0, 0.72 * H}, t10[3] = {hx - 0.07 * H, 0, 0.70 * H};
    double rbak[3] = {hx - 0.07 * H, -0.045 * H, 0.76 * H};
    put(&g, "C7", c7);
    put(&g, "T10", t10);
    put(&g, "CLAV", clav);
    put(&g, "STRN", strn);
    put(&g, "RBAK", rbak);

    /* Head: markers around a centre above the neck. */
    double hc[3] = {hx + 0.01 * H, 0, 0.93 * H};
    for (int s = 0; s < 2; s++) {
        const char side = s ? 'R' : 'L';
        const double lat = s ? -1.0 : 1.0;
        double p[3];
        vm_set(p, hc[0] + 0.05 * H, hc[1] + lat * 0.035 * H, hc[2] + 0.01 * H);
        put_side(&g, side, "FHD", p);
        vm_set(p, hc[0] - 0.055 * H, hc[1] + lat * 0.035 * H, hc[2]);
        put_side(&g, side, "BHD", p);
    }

    /* Arms hanging, elbows flexed 20 degrees, palms facing the thighs. */
    const double flex = 20.0 * M_PI / 180.0;
    const double fdir[3] = {sin(flex), 0, -cos(flex)}; /* elbow -> wrist */
    const double thumb[3] = {cos(flex), 0, sin(flex)}; /* radial side, forward */
    for (int s = 0; s < 2; s++) {
        const char side = s ? 'R' : 'L';
        const double lat = s ? -1.0 : 1.0;
        double sho[3] = {hx - 0.005 * H, lat * 0.11 * H, 0.815 * H};
        double sjc[3], ejc[3], wjc[3], wri[3], p[3];
        put_side(&g, side, "SHO", sho);
        vm_copy(sjc, sho);
        sjc[2] -= mm[CALIB_L_SHOULDER_OFFSET].value + r;
        vm_copy(ejc, sjc);
        ejc[2] -= 0.186 * H;
        vm_axpy(wjc, ejc, 0.146 * H, fdir);
        vm_copy(p, ejc);
        p[1] += lat * (mm[CALIB_L_ELBOW_WIDTH].value / 2 + r);
        put_side(&g, side, "ELB", p);
        vm_copy(wri, wjc);
        wri[1] += lat * (mm[CALIB_L_WRIST_WIDTH].value / 2 + r);
        vm_axpy(p, wri, 0.02 * H, thumb);
        put_side(&g, side, "WRA", p);
        vm_axpy(p, wri, -0.02 * H, thumb);
        put_side(&g, side, "WRB", p);
        vm_axpy(p, wjc, 0.05 * H, fdir);
        vm_axpy(p, p, 0.005 * H, thumb);
        p[1] += lat * (mm[CALIB_L_HAND_THICKNESS].value / 2 + r);
        put_side(&g, side, "FIN", p);
        /* Plug-in Gait Ai extras: upper-arm and forearm markers. */
        vm_copy(p, ejc);
        p[2] += 0.5 * 0.186 * H;
        p[0] -= 0.01 * H;
        p[1] += lat * 0.035 * H;
        put_side(&g, side, "UPA", p);
        vm_axpy(p, ejc, 0.5 * 0.146 * H, fdir);
        vm_axpy(p, p, 0.01 * H, thumb);
        p[1] += lat * 0.03 * H;
        put_side(&g, side, "FRM", p);
    }
    if (g.n > cap)
        return SOLVER_EINVAL;
    return (int)g.n;
}
