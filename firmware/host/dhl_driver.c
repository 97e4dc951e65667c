/* The core on stdin/stdout, for differential tests against the Python simulator
 * (tests/test_firmware.py). One command per line:
 *   T <t_us> <hex bytes or ->    step at t_us with these received bytes; prints "O <hex or ->"
 *   Q                            prints "S <state> <faults> <targets_applied> <rx_dropped> q_0 .. q_n-1"
 * The config is the board's (dhl_robot.h from the robot YAML). */
#include <inttypes.h>
#include <stdio.h>
#include <stdlib.h>

#include "dhl_config.h"
#include "dhl_host.h"

static dhl_mcu_t mcu;
static host_sink_t sink;
static char line[1 << 20];
static uint8_t data[1 << 19];

static int hexval(char c)
{
    if (c >= '0' && c <= '9') return c - '0';
    if (c >= 'a' && c <= 'f') return c - 'a' + 10;
    if (c >= 'A' && c <= 'F') return c - 'A' + 10;
    return -1;
}

int main(void)
{
    int booted = 0;
    while (fgets(line, sizeof line, stdin)) {
        if (line[0] == 'T') {
            char *p = line + 1;
            uint64_t t = strtoull(p, &p, 10);
            while (*p == ' ') p++;
            size_t n = 0;
            while (hexval(p[0]) >= 0 && hexval(p[1]) >= 0 && n < sizeof data) {
                data[n++] = (uint8_t)(hexval(p[0]) * 16 + hexval(p[1]));
                p += 2;
            }
            if (!booted) {
                dhl_mcu_init(&mcu, &dhl_board_config, t, host_sink_send, &sink);
                booted = 1;
            }
            sink.n = 0;
            dhl_mcu_step(&mcu, data, n, t);
            fputs("O ", stdout);
            if (sink.n == 0) fputc('-', stdout);
            for (size_t i = 0; i < sink.n; i++) printf("%02x", sink.buf[i]);
            fputc('\n', stdout);
        } else if (line[0] == 'Q' && booted) {
            printf("S %d %u %" PRIu32 " %" PRIu32, (int)mcu.state, (unsigned)mcu.faults, mcu.counters.targets_applied,
                   dhl_rx_dropped(&mcu.dec.stats));
            for (uint8_t i = 0; i < mcu.joints.n; i++) printf(" %.9g", (double)mcu.joints.q[i]);
            fputc('\n', stdout);
        }
        fflush(stdout);
    }
    return 0;
}
