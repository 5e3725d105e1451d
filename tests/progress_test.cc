// The streaming commands' progress lines as a log sees them (stderr not a terminal).
#include "client/cli/progress.h"

#include <gtest/gtest.h>

#include <iostream>
#include <sstream>
#include <string>

#include "absl/strings/match.h"

namespace sm4depth::cli {
namespace {

// std::cerr captured for the test's scope.
class CapturedStderr {
 public:
  CapturedStderr() : old_(std::cerr.rdbuf(out_.rdbuf())) {}
  ~CapturedStderr() { std::cerr.rdbuf(old_); }
  std::string Text() const { return out_.str(); }

 private:
  std::ostringstream out_;
  std::streambuf* old_;
};

int Count(const std::string& text, const std::string& what) {
  int n = 0;
  for (size_t at = text.find(what); at != std::string::npos; at = text.find(what, at + 1)) ++n;
  return n;
}

TEST(Progress, ALogShowsTheFinalLineOnceWhenTheLastUpdateCameWithTheLastFrame) {
  CapturedStderr err;
  ProgressReporter progress("video", 3, std::chrono::milliseconds(0));
  for (int done = 1; done <= 3; ++done) progress.Update(done, 0);
  progress.Finish(3, 0);
  const std::string text = err.Text();
  EXPECT_EQ(Count(text, "video: 3/3 frames"), 1) << text;
  EXPECT_EQ(Count(text, "\n"), 3) << text;
  EXPECT_TRUE(absl::EndsWith(text, "0:00 elapsed\n")) << "no ETA once all have come: " << text;
  EXPECT_FALSE(absl::StrContains(text, "3/3 frames, ETA")) << text;
  EXPECT_EQ(text.find('\r'), std::string::npos) << text;
}

TEST(Progress, ALogShowsTheFinalLineWhenItDiffersFromTheLastOneWritten) {
  CapturedStderr err;
  ProgressReporter progress("stereo", 5, std::chrono::milliseconds(0));
  progress.Update(2, 0);
  progress.Update(3, 1);
  progress.Finish(3, 1);  // the video ended early: the last update is the final state
  progress.Finish(3, 1);
  EXPECT_EQ(Count(err.Text(), "stereo: 3/5 frames"), 1) << err.Text();
  CapturedStderr again;
  ProgressReporter cut("stereo", 5, std::chrono::milliseconds(0));
  cut.Update(2, 0);
  cut.Finish(4, 0);  // frames came after the last line
  EXPECT_TRUE(absl::StrContains(again.Text(), "stereo: 4/5 frames")) << again.Text();
}

TEST(Progress, InputsThatCouldNotBeSentCountAsDoneAndFailedButNotInTheRate) {
  CapturedStderr err;
  ProgressReporter progress("image", 4, std::chrono::milliseconds(0));
  progress.Print("sm4depth: b.png: corrupt");
  progress.CountUnsent(1);
  progress.Update(3, 0);
  progress.Finish(3, 0);
  const std::string text = err.Text();
  EXPECT_TRUE(absl::StartsWith(text, "sm4depth: b.png: corrupt\n")) << text;
  EXPECT_TRUE(absl::StrContains(text, "image: 4/4 frames, ")) << text;
  EXPECT_TRUE(absl::StrContains(text, ", 1 failed, ")) << text;
}

TEST(Progress, NothingIsWrittenForAStreamThatGaveNoFrame) {
  CapturedStderr err;
  ProgressReporter progress("video", -1, std::chrono::milliseconds(0));
  progress.Finish(0, 0);
  EXPECT_EQ(err.Text(), "");
}

}  // namespace
}  // namespace sm4depth::cli
