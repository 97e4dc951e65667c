/* Built only with make POLICY=<dir> (the output of `dhlearn export --target c`): the exported
 * policy step compiled into the firmware. The build refuses a policy whose limits hash differs
 * from the firmware's own (both come from the robot YAML); at boot the step is run once on the
 * state the exporter recorded with ONNX Runtime's answer, and must agree within 1e-5 rad. */
#include <math.h>
#include <stdint.h>

#include "dhl_policy.h"
#include "dhl_robot.h"
#include "policy_selftest.h"

_Static_assert(DHL_POLICY_LIMITS_HASH == DHL_ROBOT_LIMITS_HASH,
               "the policy was exported for other joint limits than this firmware enforces");
_Static_assert(DHL_POLICY_N_JOINTS == DHL_ROBOT_N_JOINTS, "the policy's joint count is not the robot's");

#define SELFTEST_TOL_RAD 1e-5f

float dhl_policy_selftest_error = -1.0f;

int dhl_policy_selftest(void)
{
    static const float q[] = DHL_POLICY_CHECK_Q, qt[] = DHL_POLICY_CHECK_Q_TARGET, goal[] = DHL_POLICY_CHECK_GOAL;
    static const float want[] = DHL_POLICY_CHECK_Q_TARGET_NEXT;
    float next[DHL_POLICY_N_JOINTS], tool[3], action[DHL_POLICY_N_JOINTS];
    dhl_policy_step(q, qt, goal, next, tool, action);
    float err = 0.0f;
    for (unsigned i = 0; i < DHL_POLICY_N_JOINTS; i++) {
        float d = fabsf(next[i] - want[i]);
        if (!(d <= err)) /* NaN counts as a failure */
            err = isnan(d) ? INFINITY : d;
    }
    dhl_policy_selftest_error = err;
    return err <= SELFTEST_TOL_RAD;
}
