// Ctrl-C for the streaming commands. The first SIGINT (or SIGTERM, or SIGHUP) asks to stop
// reading and to finish the frames in flight; a second one, to cancel those too. Either way
// every file is closed properly before the command exits 130.
#ifndef SM4DEPTH_CLIENT_CLI_INTERRUPT_H_
#define SM4DEPTH_CLIENT_CLI_INTERRUPT_H_

namespace sm4depth::cli {

inline constexpr int kExitInterrupted = 130;

void InstallInterruptHandlers();
// How many interrupts have arrived since InstallInterruptHandlers.
int InterruptCount();

}  // namespace sm4depth::cli

#endif  // SM4DEPTH_CLIENT_CLI_INTERRUPT_H_
