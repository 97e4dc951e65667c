#ifndef DHL_POLICY_SELFTEST_H
#define DHL_POLICY_SELFTEST_H

/* 1 if the compiled policy step reproduces ONNX Runtime on the exporter's check state. */
int dhl_policy_selftest(void);
extern float dhl_policy_selftest_error; /* rad; -1 before the test ran (readable with gdb) */

#endif
